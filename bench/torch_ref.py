"""PyTorch equivalent of `msg-server bench --what model`: HF Dinov2Model (dinov2-base shape,
random init) + a PyTorch TransformerDecoder of the AoMSG-S-4 shape with RoIAlign object
features, 224 x 224 frames, 4 boxes a frame. Prints the same JSON as msg-server bench.

Usage: python bench/torch_ref.py --batches 1,8 --precision f32|bf16 [--iters 5] [--threads 2]
"""

import argparse
import json
import statistics
import time
from typing import Any

import torch
import torch.nn as nn
from transformers import Dinov2Config, Dinov2Model

try:
    from torchvision.ops import roi_align
except Exception:  # torchvision missing: RoIAlign is a negligible share of the work
    roi_align = None


# torch is not installed where mypy runs (.ci/python_lint.sh): its Module is Any there.
class Decoder(nn.Module):  # type: ignore[misc]
    """The AoMSG decoder's shape: box queries conditioned on RoI and mean place features."""

    def __init__(
        self, feat: int = 768, hidden: int = 384, heads: int = 6, layers: int = 4, out: int = 1024
    ) -> None:
        super().__init__()
        layer = nn.TransformerDecoderLayer(
            hidden, heads, 4 * hidden, dropout=0.0, activation="gelu", batch_first=True
        )
        self.decoder = nn.TransformerDecoder(layer, layers, norm=nn.LayerNorm(hidden))
        self.box_emb = nn.Linear(4, hidden, bias=False)
        self.object_proj = nn.Linear(feat, hidden, bias=False)
        self.place_proj = nn.Linear(feat, hidden, bias=False)
        self.object_head = nn.Linear(hidden, out)
        self.place_head = nn.Linear(hidden, out)
        self.pos_embed = nn.Parameter(torch.zeros(1, 257, hidden))

    def forward(self, tokens: torch.Tensor, boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, k = boxes.shape[:2]
        patches = tokens[:, 1:].reshape(b, 16, 16, -1).permute(0, 3, 1, 2)
        if roi_align is not None:
            rois = roi_align(
                patches.float(), list(boxes.float()), output_size=(1, 1), spatial_scale=16 / 224
            ).flatten(1)
        else:
            rois = patches.float().mean((2, 3)).repeat_interleave(k, 0)
        rois = rois.to(tokens.dtype).reshape(b, k, -1)
        whole = torch.tensor([0.0, 0, 224, 224], dtype=tokens.dtype).expand(b, 1, 4)
        query = self.box_emb(torch.cat([whole, boxes.to(tokens.dtype)], 1) / 224)
        place = self.place_proj(tokens)
        query = query + torch.cat([place.mean(1, keepdim=True), self.object_proj(rois)], 1)
        x = self.decoder(query, place + self.pos_embed[:, : place.shape[1]])
        return self.place_head(x[:, 0]), self.object_head(x[:, 1:])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--precision", choices=["f32", "bf16"], default="f32")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = Dinov2Config(
        hidden_size=768, num_hidden_layers=12, num_attention_heads=12, patch_size=14, image_size=518
    )
    backbone = Dinov2Model(cfg).eval()
    decoder = Decoder().eval()
    boxes1 = torch.tensor([[10.0, 20, 100, 150], [120, 30, 200, 90], [0, 100, 224, 224], [60, 60, 90, 200]])
    rows: list[dict[str, Any]] = []

    def run(px: torch.Tensor, boxes: torch.Tensor) -> None:
        with (
            torch.inference_mode(),
            torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.precision == "bf16"),
        ):
            tokens = backbone(pixel_values=px).last_hidden_state
            decoder(tokens, boxes)

    for b in [int(x) for x in args.batches.split(",")]:
        px = torch.randn(b, 3, 224, 224)
        boxes = boxes1.expand(b, 4, 4).contiguous()
        run(px, boxes)
        times: list[float] = []
        for _ in range(max(1, args.iters)):
            t = time.perf_counter()
            run(px, boxes)
            times.append(time.perf_counter() - t)
        s = statistics.median(times)
        rows.append({"batch": b, "ms_per_batch": s * 1e3, "frames_per_s": b / s})
    print(
        json.dumps(
            {
                "target": "model",
                "impl": f"pytorch {torch.__version__}",
                "precision": args.precision,
                "threads": torch.get_num_threads(),
                "boxes_per_frame": 4,
                "results": rows,
            }
        )
    )


if __name__ == "__main__":
    main()
