"""PyTorch's own bf16 drift on the fixture DINOv2: last_hidden_state under bf16 autocast vs
f32 on the fixture pixels, the yardstick for msg-server's bf16 backbone
(tests/bf16_agreement.rs). Needs torch, transformers, safetensors and ../shared.

    python bench/torch_bf16_drift.py [../shared/fixtures/reference/41069025]
"""

import sys

import torch
import transformers
from safetensors.torch import load_file

fx = sys.argv[1] if len(sys.argv) > 1 else "../shared/fixtures/reference/41069025"
pixels = load_file(f"{fx}/expected/pixels.safetensors")["pixel_values"].float()
model = transformers.Dinov2Model.from_pretrained(f"{fx}/dinov2-tiny").eval()
with torch.no_grad():
    f32 = model(pixel_values=pixels).last_hidden_state
    with torch.autocast("cpu", dtype=torch.bfloat16):
        bf16 = model(pixel_values=pixels).last_hidden_state.float()
cls = torch.nn.functional.cosine_similarity(f32[:, 0], bf16[:, 0], dim=-1)
rel = ((f32 - bf16).norm() / f32.norm()).item()
print(
    f"torch {torch.__version__} bf16 autocast vs f32: relative error {rel:.4f}, "
    f"CLS cosine mean {cls.mean():.6f} min {cls.min():.6f}"
)
