"""PyTorch's own bf16 drift on the fixture GroundingDINO: outputs under bf16 autocast vs f32
on the fixture pixels of each single-image case, the yardstick for msg-server's bf16 detector
(tests/it/detector/bf16_agreement.rs measures the same quantities). Needs torch,
transformers, safetensors and ../shared.

    python bench/torch_gdino_bf16_drift.py [../shared/fixtures/grounding-dino/41069025]

Per case: the relative error (|bf16 - f32| / |f32|, Frobenius) of the encoder's last vision
and text states. The decoder's outputs are not compared: on this tiny random model bf16
autocast already changes which 900 proposals are selected (about 80 of PyTorch's own 900
reference points survive it), so the per-query outputs are not comparable.
"""

import json
import sys

import torch
import transformers
from safetensors.torch import load_file

fx = sys.argv[1] if len(sys.argv) > 1 else "../shared/fixtures/grounding-dino/41069025"
with open(f"{fx}/expected/run.json") as f:
    run = json.load(f)
model = transformers.GroundingDinoForObjectDetection.from_pretrained(f"{fx}/gdino-tiny").eval()
mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


for case, spec in run["cases"].items():
    if len(spec["images"]) != 1:
        continue
    exp = load_file(f"{fx}/expected/{case}.safetensors")
    pixels = ((exp["pixels_u8"].float() / 255.0) - mean) / std
    inputs = dict(
        pixel_values=pixels,
        pixel_mask=exp["pixel_mask"].long(),
        input_ids=exp["input_ids"].long(),
        attention_mask=exp["attention_mask"].long(),
        token_type_ids=exp["token_type_ids"].long(),
    )
    with torch.no_grad():
        f32 = model(**inputs)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            bf16 = model(**inputs)
    rel: dict[str, float] = {}
    for side in ("vision", "text"):
        a = getattr(f32, f"encoder_last_hidden_state_{side}")
        b = getattr(bf16, f"encoder_last_hidden_state_{side}").float()
        rel[side] = ((a - b).norm() / a.norm()).item()
    print(
        f"torch {torch.__version__} {case}: bf16 autocast vs f32, encoder state relative error: "
        f"vision {rel['vision']:.4f}, text {rel['text']:.4f}"
    )
