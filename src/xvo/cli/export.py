"""``xvo export``: ONNX export of a checkpoint's teacher graph, verified with onnxruntime."""

from __future__ import annotations

import argparse

EPILOG = """\
The graph (docs/inference.md): inputs `image1`, `image2` uint8 (N, H, W, 3) RGB frames of any
size (resized inside, bilinear antialiased, and divided by 255); outputs `translation` (N, 3) m,
`euler` (N, 3) deg, `pose` (N, 4, 4) T_rel, `fisher` (N, 3, 3) and `entropy` (N,) nats. With
--raw: input `pair` (N, 6, H, W) float32 in [0, 1] at the model's input size, outputs
translation, euler, fisher. Metadata (xvo_version, config, input_size) in the model's
metadata_props.
Example:
  xvo export --model runs/teacher/model.safetensors --out teacher.onnx
"""


MAX_OPSET = 21
"""The newest ONNX opset torch.onnx writes for these graphs (newer ones it cannot emit)."""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="export a model's teacher graph to ONNX",
                              description="Export the teacher graph (preprocessing, pose, matrix-Fisher A and its "
                              "entropy) of a checkpoint to ONNX and check it against PyTorch with onnxruntime.",
                              epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, metavar="CKPT", help="checkpoint (.safetensors, its .json, or folder)")
    p.add_argument("--out", required=True, metavar="FILE", help="output .onnx file")
    p.add_argument("--raw", action="store_true", help="the bare network: float32 pair input at the input size, no entropy")
    p.add_argument("--opset", type=int, default=18, help="ONNX opset (>= 18; >= 17 with --raw; default 18)")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime parity check")
    p.add_argument("--tolerance", type=float, default=1e-4, help="max abs difference allowed by the check")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import math
    import sys
    from pathlib import Path

    from ..errors import InputError, XvoError
    from ..fileio import check_out_dir
    from ..model import load_model
    from ..model.export import check_onnx, export_onnx

    need = 17 if args.raw else 18
    if not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise InputError(f"--tolerance must be a positive finite number, got {args.tolerance}")
    if args.opset > MAX_OPSET:
        raise XvoError(f"--opset {args.opset}: this exporter writes opsets {need}-{MAX_OPSET}")
    if args.opset < need:
        raise XvoError(f"--opset {args.opset}: need {need} or newer "
                       f"({'grid_sample, layer norm' if args.raw else 'antialiased Resize'})")
    out = Path(args.out)
    if out.is_dir():
        raise InputError("--out must be a file name (e.g. model.onnx), but a folder is there", out)
    check_out_dir(out.parent, "--out's folder")
    model = load_model(args.model).float()
    path = export_onnx(model, args.out, opset=args.opset, preprocess=not args.raw)
    print(f"wrote {path}")
    if model.config.rotation == "fisher-mode":
        print("note: this model's trajectories take the rotation from the mode of A (U V^T of the proper SVD of "
              "`fisher`), as `xvo run` does; the graph's `euler` and `pose` are the regressed angles", file=sys.stderr)
    if not args.no_check:
        try:
            err = check_onnx(model, path)
        except ImportError:
            print("onnxruntime not installed: parity check skipped (pip install xvo[onnx])", file=sys.stderr)
            return 0
        print(f"onnxruntime vs PyTorch: max abs difference {err:.2e}")
        if err > args.tolerance:
            print(f"error: difference above --tolerance {args.tolerance}", file=sys.stderr)
            return 1
    return 0
