"""Times HF transformers' GroundingDinoForObjectDetection on the grounding-dino-tiny architecture
(GroundingDinoConfig() defaults: Swin-T, BERT-base, d_model 256, 6+6 layers, 900 queries) with
random weights, on the same inputs as `msg-server bench --what detector`: one 800x1066 and
one 480x640 frame, the 44-token ARKitScenes prompt (placeholder word ids, same separators).

    python3 bench/torch_gdino.py [--runs 2] [--threads 2] [--bf16]

--bf16 runs under torch.autocast("cpu", dtype=torch.bfloat16) (linears, matmuls and convs in
bf16, PyTorch's own mixed precision).
"""

import argparse
import contextlib
import resource
import sys
import time
from typing import Any

import torch
from transformers import GroundingDinoConfig, GroundingDinoForObjectDetection

p = argparse.ArgumentParser()
p.add_argument("--runs", type=int, default=2)
p.add_argument("--threads", type=int, default=2)
p.add_argument("--sizes", default="800x1066,480x640")
p.add_argument("--bf16", action="store_true", help="bf16 autocast")
p.add_argument(
    "--json", action="store_true", help="one JSON report on stdout (for bench/compare_detector.sh)"
)
args = p.parse_args()
torch.set_num_threads(args.threads)
torch.manual_seed(0)

cfg = GroundingDinoConfig()
t = time.perf_counter()
model = GroundingDinoForObjectDetection(cfg).eval()
n_params = sum(p.numel() for p in model.parameters())


def log(*a: Any, **k: Any) -> None:
    """Progress lines: on stderr when stdout carries the JSON report."""
    if args.json:
        print(*a, file=sys.stderr, **k)
    else:
        print(*a, **k)


log(
    f"built in {time.perf_counter() - t:.1f}s, {n_params / 1e6:.1f}M parameters, "
    f"threads {torch.get_num_threads()}"
)

# Same layout as the Rust bench's prompt: [CLS], 17 phrases (25 word pieces), 17 dots, [SEP].
pieces = [1, 1, 1, 1, 1, 1, 1, 1, 2, 1, 3, 2, 1, 1, 1, 3, 3]
ids, nxt = [101], 2000
for n in pieces:
    for _ in range(n):
        ids.append(nxt)
        nxt += 7
    ids.append(1012)
ids.append(102)
assert len(ids) == 44
input_ids = torch.tensor([ids])

stages: dict[str, float] = {}


def timed(name: str, module: Any) -> None:
    def pre(mod: Any, inp: Any) -> None:
        stages[name + "_start"] = time.perf_counter()

    def post(mod: Any, inp: Any, out: Any) -> None:
        stages[name] = time.perf_counter() - stages[name + "_start"]

    module.register_forward_pre_hook(pre)
    module.register_forward_hook(post)


timed("swin", model.model.backbone)
timed("bert", model.model.text_backbone)
timed("encoder", model.model.encoder)
timed("decoder", model.model.decoder)


def rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# (wall s, the stages' s, the rest s) of each measured run
Totals = list[tuple[float, dict[str, float], float]]


def mean_of(totals: Totals, k: str) -> float:
    return sum(s[k] for _, s, _ in totals) / len(totals)


results: list[dict[str, Any]] = []
for size in args.sizes.split(","):
    h, w = map(int, size.split("x"))
    pixels = torch.randn(1, 3, h, w)
    mask = torch.ones(1, h, w, dtype=torch.long)
    totals: Totals = []
    for i in range(args.runs + 1):
        t = time.perf_counter()
        autocast = torch.autocast("cpu", dtype=torch.bfloat16) if args.bf16 else contextlib.nullcontext()
        with torch.no_grad(), autocast:
            model(
                pixel_values=pixels,
                pixel_mask=mask,
                input_ids=input_ids,
                attention_mask=torch.ones_like(input_ids),
            )
        wall = time.perf_counter() - t
        rest = wall - sum(stages[k] for k in ("swin", "bert", "encoder", "decoder"))
        log(
            f"{h}x{w} run {i}{' (warm-up)' if i == 0 else ''}: {wall:.2f}s (swin {stages['swin']:.2f}, "
            f"bert {stages['bert']:.3f}, encoder {stages['encoder']:.2f}, decoder {stages['decoder']:.2f}, "
            f"rest {rest:.2f}) peak RSS {rss_mib():.0f} MiB"
        )
        if i > 0 or args.runs == 0:
            totals.append((wall, dict(stages), rest))
    n = len(totals)
    results.append({"height": h, "width": w, "seconds_per_frame": sum(t for t, _, _ in totals) / n})
    log(
        f"RESULT {h}x{w}: {sum(t for t, _, _ in totals) / n:.2f} s/frame (mean of {n}): "
        f"swin {mean_of(totals, 'swin'):.2f}, bert {mean_of(totals, 'bert'):.3f}, "
        f"encoder {mean_of(totals, 'encoder'):.2f}, decoder {mean_of(totals, 'decoder'):.2f}, "
        f"rest {sum(r for _, _, r in totals) / n:.2f}; peak RSS {rss_mib():.0f} MiB"
    )

if args.json:
    import json

    print(
        json.dumps(
            {"target": "detector", "bf16_autocast": args.bf16, "results": results, "peak_rss_mib": rss_mib()}
        )
    )
