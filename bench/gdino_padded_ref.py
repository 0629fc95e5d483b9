"""A second GroundingDINO reference for the padded-batch path (issue 29): Hugging Face
transformers' GroundingDinoForObjectDetection on a landscape and a portrait frame run as ONE
zero-padded batch and each alone, with a tiny random model of the shipped fixture's architecture
whose weights after the backbones are scaled up (--gain), with the image-text fusion switched on
(--fusion-scale; its init 1e-4 mutes it) and the logits kept off the sigmoid's flat ends
(--logit-scale), so that differences on the padding path show.

    python3 bench/gdino_padded_ref.py --fixture ../shared/fixtures/grounding-dino/41069025 \
        --frames ../shared/data/arkitscenes-minival/41069025/41069025_frames/lowres_wide \
        --landscape 41069025_599.357.png --portrait 41069025_649.370.png --out OUT [--stages]

(tests/fixtures/gdino-padded/README.md has the committed small fixture's command line.) Needs
torch, torchvision (without it transformers uses its PIL image processor, whose resize differs
from the contract's by a level here and there), transformers 5.23 (the contract's version),
safetensors and pillow. Writes, under OUT:
- `model/`: config.json, model.safetensors (HF names; `--half` stores f16, and the reference
  runs on exactly those f16-rounded weights), the tokenizer and processor files of the
  fixture's gdino-tiny (preprocessor_config.json with the chosen sizes).
- `inputs/landscape.png`, `inputs/portrait.png`: the two frames (the second turned 90 degrees).
- `expected/batch.safetensors`, `expected/landscape.safetensors`, `expected/portrait.safetensors`:
  `pixels_u8` [B,3,H,W], `pixel_mask` [B,H,W], `input_ids`, `attention_mask` [B,T]; outputs
  `logits` [B,Q,T] (only the prompt's T columns: the other 256 - T are -inf), `pred_boxes`
  [B,Q,4], `init_reference_points` [B,Q,4], `intermediate_reference_points` [B,L,Q,4],
  `encoder_last_hidden_state_text` [B,T,d], `encoder_last_hidden_state_vision` [B,S,d],
  `topk_proposals` [B,Q] (i64); encoder inputs `mask_level{l}` [B,h,w] (u8, 1 = real),
  `valid_ratios` [B,L,2], `vision_position_embedding` [B,S,d] (with level_embed),
  `encoder_reference_points` [B,S,L,2]; with `--stages` also `backbone_stage{2,3,4}`,
  `input_proj_level{l}` and `position_embedding_level{l}` (NCHW). `--compact` leaves out the
  pixel-sized, [B,S,...] and reference-point tensors.
- `run.json`: the settings, the score gap between the last selected and the next proposal per
  run (`topk_margin`), score quantiles, versions.
"""

import argparse
import json
import shutil
from pathlib import Path
from typing import Any, Callable

import torch
from PIL import Image
from safetensors.torch import load_file, save_file
from transformers import (
    GroundingDinoConfig,
    GroundingDinoForObjectDetection,
    GroundingDinoProcessor,
)
from transformers.models.grounding_dino.modeling_grounding_dino import GroundingDinoEncoder

p = argparse.ArgumentParser()
p.add_argument("--fixture", required=True, help="folder holding gdino-tiny/ and expected/run.json")
p.add_argument("--frames", required=True, help="folder of the video's lowres_wide frames")
p.add_argument("--landscape", default="41069025_600.857.png")
p.add_argument("--portrait", default="41069025_650.356.png", help="turned 90 degrees counter-clockwise")
p.add_argument("--out", required=True)
p.add_argument("--seed", type=int, default=7)
p.add_argument(
    "--gain", type=float, default=1.5, help="factor on the init of every weight matrix after the backbone"
)
p.add_argument("--backbone-gain", type=float, default=1.0, help="the same for the Swin and BERT backbones")
p.add_argument("--fusion-scale", type=float, default=0.3, help="vision_param / text_param (init 1e-4)")
p.add_argument("--logit-scale", type=float, default=0.3, help="factor on the encoder's last text LayerNorm")
p.add_argument("--shortest-edge", type=int, default=800)
p.add_argument("--longest-edge", type=int, default=1333)
p.add_argument(
    "--num-queries",
    default="900",
    help="an int, or 'auto': the count in 300..400 whose score gap to the next proposal is widest "
    "in all runs",
)
p.add_argument(
    "--frame-scale", type=float, default=1.0, help="shrink the frames first (small committed inputs)"
)
p.add_argument("--compact", action="store_true", help="leave out the pixel-sized and [B,S,...] tensors")
p.add_argument("--prompt", help="default: the fixture's (run.json)")
p.add_argument("--half", action="store_true", help="store the weights as f16 (the reference uses them)")
p.add_argument("--threads", type=int, default=2)
p.add_argument("--stages", action="store_true", help="also store backbone_stage{2,3,4}, input_proj_level{l}")
args = p.parse_args()
torch.set_num_threads(args.threads)

fixture = Path(args.fixture)
src = fixture / "gdino-tiny"
out = Path(args.out)
model_dir = out / "model"
for d in (model_dir, out / "inputs", out / "expected"):
    d.mkdir(parents=True, exist_ok=True)
prompt = args.prompt or json.loads((fixture / "expected" / "run.json").read_text())["prompt"]

# --- the model -------------------------------------------------------------------------------
cfg = GroundingDinoConfig.from_pretrained(src)
cfg.num_queries = 900  # the same random stream whatever --num-queries says
torch.manual_seed(args.seed)
model = GroundingDinoForObjectDetection(cfg).eval()
g = torch.Generator().manual_seed(args.seed + 1)
with torch.no_grad():
    for name, t in model.named_parameters():
        if name.endswith(("vision_param", "text_param")):
            t.fill_(args.fusion_scale)
        elif t.dim() >= 2 and "norm" not in name and "embeddings" not in name:
            if t.abs().max() == 0:  # zero-initialised box-head output layers
                t.copy_(torch.randn(t.shape, generator=g) * 0.02)
            t.mul_(args.backbone_gain if "backbone" in name else args.gain)
        elif name.endswith("bias") and t.abs().max() == 0 and "norm" not in name:
            t.copy_(torch.randn(t.shape, generator=g) * 0.02)
    # The class logits are dot products with the encoder's text output, which leaves through a
    # LayerNorm: scaling that norm scales the logits (random models saturate the sigmoid).
    text_out = model.model.encoder.layers[-1].text_enhancer_layer.layer_norm_after
    text_out.weight.mul_(args.logit_scale)
    text_out.bias.mul_(args.logit_scale)
    if args.half:
        for t in model.parameters():
            t.copy_(t.half().float())

for f in ("tokenizer.json", "tokenizer_config.json", "processor_config.json"):
    shutil.copyfile(src / f, model_dir / f)
pre = json.loads((src / "preprocessor_config.json").read_text())
pre["size"] = {"shortest_edge": args.shortest_edge, "longest_edge": args.longest_edge}
(model_dir / "preprocessor_config.json").write_text(json.dumps(pre, indent=2) + "\n")
proc_cfg = json.loads((src / "processor_config.json").read_text())
if "image_processor" in proc_cfg:
    proc_cfg["image_processor"]["size"] = pre["size"]
    (model_dir / "processor_config.json").write_text(json.dumps(proc_cfg, indent=2) + "\n")
processor = GroundingDinoProcessor.from_pretrained(model_dir)
# The contract's image processor is the torchvision backend (uint8 antialiased resize); without
# torchvision transformers falls back to the PIL one, whose pixels differ by a level in places.
image_processor = type(processor.image_processor)
assert image_processor.__name__ == "GroundingDinoImageProcessor", image_processor

# --- the frames ------------------------------------------------------------------------------
frames = Path(args.frames)
land = Image.open(frames / args.landscape).convert("RGB")
port = Image.open(frames / args.portrait).convert("RGB").transpose(Image.Transpose.ROTATE_90)
if args.frame_scale != 1.0:
    land, port = (
        im.resize(
            (round(im.width * args.frame_scale), round(im.height * args.frame_scale)), Image.Resampling.BOX
        )
        for im in (land, port)
    )
land.save(out / "inputs" / "landscape.png", optimize=True)
port.save(out / "inputs" / "portrait.png", optimize=True)
cases = {"batch": [land, port], "landscape": [land], "portrait": [port]}


def cell_scores(m: Any, images: list[Image.Image]) -> torch.Tensor:
    """Per encoder cell, the max logit over the prompt: what the top-`num_queries` ranks."""
    with torch.no_grad():
        inputs = processor(images=images, text=[prompt] * len(images), return_tensors="pt")
        return m(**inputs).enc_outputs_class.max(-1)[0]


if args.num_queries == "auto":
    ranked = [cell_scores(model, ims).sort(dim=1, descending=True)[0] for ims in cases.values()]
    gaps = torch.stack([(r[:, 299:400] - r[:, 300:401]).amin(0) for r in ranked]).amin(0)
    num_queries = 300 + int(gaps.argmax())
    print(f"num_queries {num_queries}: smallest gap to the next proposal {float(gaps.max()):.2e}")
else:
    num_queries = int(args.num_queries)
if num_queries != 900:
    # Only the learned content queries depend on the count: keep the first rows.
    state = model.state_dict()
    state["model.query_position_embeddings.weight"] = state["model.query_position_embeddings.weight"][
        :num_queries
    ]
    cfg.num_queries = num_queries
    model = GroundingDinoForObjectDetection(cfg).eval()
    model.load_state_dict(state)

model.save_pretrained(model_dir, safe_serialization=True)
if args.half:
    w = load_file(model_dir / "model.safetensors")
    save_file(
        {k: v.half().contiguous() for k, v in w.items()}, model_dir / "model.safetensors", {"format": "pt"}
    )
# What the Rust side loads, back through transformers: the run uses the stored weights.
model = GroundingDinoForObjectDetection.from_pretrained(model_dir, dtype=torch.float32).eval()

# --- hooks for the encoder's inputs ----------------------------------------------------------
captured: dict[str, Any] = {}


def encoder_pre(_mod: Any, _args: Any, kwargs: dict[str, Any]) -> None:
    captured["mask_flatten"] = (~kwargs["vision_attention_mask"]).clone()
    captured["valid_ratios"] = kwargs["valid_ratios"].clone()
    captured["vision_position_embedding"] = kwargs["vision_position_embedding"].clone()
    captured["spatial_shapes"] = [tuple(s) for s in kwargs["spatial_shapes_list"]]


def backbone_post(_mod: Any, _args: Any, result: Any) -> None:
    maps, _pos = result
    for i, (fm, _mask) in enumerate(maps):
        captured[f"backbone_stage{i + 2}"] = fm.clone()


def proj_post(level: int) -> Callable[[Any, Any, Any], None]:
    def hook(_mod: Any, _args: Any, result: Any) -> None:
        captured[f"input_proj_level{level}"] = result.clone()

    return hook


model.model.encoder.register_forward_pre_hook(encoder_pre, with_kwargs=True)
if args.stages:
    model.model.backbone.register_forward_hook(backbone_post)
    for lvl, proj in enumerate(model.model.input_proj_vision):
        proj.register_forward_hook(proj_post(lvl))

margins: list[list[float]] = []


def run(images: list[Image.Image]) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        return _run(images)


def _run(images: list[Image.Image]) -> dict[str, torch.Tensor]:
    inputs = processor(images=images, text=[prompt] * len(images), return_tensors="pt")
    o = model(**inputs)
    t = o.logits.shape[0]
    n_tok = inputs["input_ids"].shape[1]
    # The selected proposals: the top `num_queries` of the encoder's per-cell max logit.
    scores = o.enc_outputs_class.max(-1)[0]
    topk = torch.topk(scores, num_queries, dim=1)[1]
    ranked = scores.sort(dim=1, descending=True)[0]
    # The last selected against the first unselected score (how clear the selected set is).
    margins.append([float(m) for m in ranked[:, num_queries - 1] - ranked[:, num_queries]])
    mean = torch.tensor(pre["image_mean"]).view(1, 3, 1, 1) * 255
    std = torch.tensor(pre["image_std"]).view(1, 3, 1, 1) * 255
    u8 = (inputs["pixel_values"] * std + mean).round().clamp(0, 255)
    u8 = (u8 * inputs["pixel_mask"][:, None]).to(torch.uint8)
    shapes = captured["spatial_shapes"]
    res = {
        "pixels_u8": u8,
        "pixel_mask": inputs["pixel_mask"].to(torch.uint8),
        "input_ids": inputs["input_ids"],
        "attention_mask": inputs["attention_mask"],
        "logits": o.logits[:, :, :n_tok].contiguous(),
        "pred_boxes": o.pred_boxes,
        "init_reference_points": o.init_reference_points,
        "intermediate_reference_points": o.intermediate_reference_points,
        "encoder_last_hidden_state_text": o.encoder_last_hidden_state_text,
        "encoder_last_hidden_state_vision": o.encoder_last_hidden_state_vision,
        "topk_proposals": topk,
        "valid_ratios": captured["valid_ratios"],
        "vision_position_embedding": captured["vision_position_embedding"],
        "encoder_reference_points": GroundingDinoEncoder.get_reference_points(
            shapes, captured["valid_ratios"], device="cpu"
        ),
    }
    start = 0
    for lvl, (h, w) in enumerate(shapes):
        res[f"mask_level{lvl}"] = (
            captured["mask_flatten"][:, start : start + h * w].reshape(t, h, w).to(torch.uint8)
        )
        if args.stages:
            pos = (
                captured["vision_position_embedding"][:, start : start + h * w] - model.model.level_embed[lvl]
            )
            res[f"position_embedding_level{lvl}"] = pos.transpose(1, 2).reshape(t, -1, h, w)
            res[f"input_proj_level{lvl}"] = captured[f"input_proj_level{lvl}"]
        start += h * w
    if args.stages:
        for i in range(2, 5):
            res[f"backbone_stage{i}"] = captured[f"backbone_stage{i}"]
    if args.compact:
        big = ("pixels_u8", "pixel_mask", "encoder_last_hidden_state_vision", "vision_position_embedding")
        for k in (*big, "encoder_reference_points", "init_reference_points", "intermediate_reference_points"):
            del res[k]
    return {k: v.contiguous() for k, v in res.items()}


outputs = {name: run(images) for name, images in cases.items()}
for name, res in outputs.items():
    save_file(res, out / "expected" / f"{name}.safetensors")
batch = outputs["batch"]

scores = batch["logits"].sigmoid().amax(-1)
run_info = {
    "script": "bench/gdino_padded_ref.py",
    "seed": args.seed,
    "gain": args.gain,
    "backbone_gain": args.backbone_gain,
    "fusion_scale": args.fusion_scale,
    "logit_scale": args.logit_scale,
    "half": args.half,
    "num_queries": num_queries,
    "size": pre["size"],
    "prompt": prompt,
    "frames": {"landscape": args.landscape, "portrait": args.portrait + " (rotated 90 degrees)"},
    "frame_scale": args.frame_scale,
    "batch_level0_shape": list(batch["mask_level0"].shape),
    "topk_margin": dict(zip(outputs, margins)),
    "score_quantiles": [float(q) for q in torch.quantile(scores.flatten(), torch.tensor([0.5, 0.9, 0.99]))],
    "transformers": __import__("transformers").__version__,
    "torch": torch.__version__,
}
(out / "run.json").write_text(json.dumps(run_info, indent=1) + "\n")
print(json.dumps(run_info, indent=1))
