"""OpenVINO equivalent of `msg-server bench --what backbone`: HF Dinov2Model (dinov2-base
shape, random init from a local config, as bench/torch_ref.py builds it; no hub) converted
with openvino.convert_model, 224 x 224 frames, compiled for the CPU at a fixed batch (so
the position-embedding interpolation folds to a constant, as msg-server caches it). Prints
the same JSON as msg-server bench.

Usage: python bench/openvino_ref.py --batches 1,8 --precision f32|bf16 [--iters 5] [--threads 2]
        [--ir target/openvino-ir/dinov2-base.xml]
The converted model is kept at --ir and reused, so alternating runs time inference only.
Needs: pip install openvino torch transformers.
"""

import argparse
import json
import os
import statistics
import time
from typing import Any

import numpy as np
import openvino as ov


def convert(path: str) -> None:
    import torch
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(
        hidden_size=768, num_hidden_layers=12, num_attention_heads=12, patch_size=14, image_size=518
    )
    model = Dinov2Model(cfg).eval()

    # torch is not installed where mypy runs (.ci/python_lint.sh): its Module is Any there.
    class Tokens(torch.nn.Module):  # type: ignore[misc]
        """last_hidden_state only: the tokens msg-server's backbone returns."""

        def __init__(self, m: Any) -> None:
            super().__init__()
            self.m = m

        def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
            return self.m(pixel_values=pixel_values).last_hidden_state

    example = torch.randn(1, 3, 224, 224)
    with torch.no_grad():
        if hasattr(torch.jit, "trace"):
            ir = ov.convert_model(Tokens(model), example_input=example, input=[(-1, 3, 224, 224)])
        else:
            # torch without TorchScript (2.16 on): OpenVINO converts a torch.export program,
            # its batch dimension left dynamic as the traced IR's was.
            # (A batch-1 example would specialise the batch to 1.)
            batch = torch.export.Dim("batch", min=1, max=64)
            program = torch.export.export(
                Tokens(model), (torch.randn(2, 3, 224, 224),), dynamic_shapes=({0: batch},)
            )
            ir = ov.convert_model(program)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    # f32 weights in the file: the bf16 row is the runtime's precision hint, not a compressed IR.
    ov.save_model(ir, path, compress_to_fp16=False)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batches", default="1,8")
    ap.add_argument("--precision", choices=["f32", "bf16"], default="f32")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--ir", default="target/openvino-ir/dinov2-base.xml")
    args = ap.parse_args()
    if not os.path.isfile(args.ir):
        convert(args.ir)
    core = ov.Core()
    config = {
        "INFERENCE_NUM_THREADS": args.threads,
        "INFERENCE_PRECISION_HINT": args.precision,
        "PERFORMANCE_HINT": "LATENCY",
    }
    rng = np.random.default_rng(0)
    rows: list[dict[str, float]] = []
    for b in [int(x) for x in args.batches.split(",")]:
        model = core.read_model(args.ir)
        model.reshape([b, 3, 224, 224])
        compiled = core.compile_model(model, "CPU", config)
        request = compiled.create_infer_request()
        px = rng.standard_normal((b, 3, 224, 224), dtype=np.float32)
        request.infer({0: px})
        times: list[float] = []
        for _ in range(max(1, args.iters)):
            t = time.perf_counter()
            request.infer({0: px})
            times.append(time.perf_counter() - t)
        s = statistics.median(times)
        rows.append({"batch": b, "ms_per_batch": s * 1e3, "frames_per_s": b / s})
        got = compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name()
    print(
        json.dumps(
            {
                "target": "backbone",
                "impl": f"openvino {ov.__version__}",
                "precision": args.precision,
                "inference_precision": got,
                "threads": args.threads,
                "results": rows,
            }
        )
    )


if __name__ == "__main__":
    main()
