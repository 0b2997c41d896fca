"""Inference speed and accuracy of every backend and precision, CPU or GPU, one JSON line per setting.

Each setting runs the teacher (no auxiliary decoders) over the same sequence of random frames
at the config's input size and reports pairs/s, the latency of one call (``batch`` pairs) and
its accuracy against the reference, float32 eager NCHW pairwise inference (what
``predict_pairs`` ran before issue 15): the largest absolute difference in translation (m),
Euler angles (deg) and rotation entropy (nats) over the sequence's pairs.

Settings (``--only`` picks some by name):

  eager-nchw        float32, NCHW, each pair on its own (the reference)
  released          the authors' released architecture (the ``released`` preset: MaskFlownet
                    stage 2, random init) run as their public code runs it: float32, NCHW, each
                    pair on its own; another network, so no accuracy columns, and every other
                    setting of the same threads and batch gets ``speedup_vs_released``
  default           what ``xvo run`` does with no option: the sequence path at ``--precision
                    auto`` (bf16 + channels-last on a CPU with native bf16, float32 elsewhere)
  pairs             the default pair path, ``XVO.predict_pairs`` (channels-last on the CPU)
  sequence          the default sequence path, ``xvo.stream.PairStream`` (``xvo run``,
                    ``Odometry``): each frame's stage-1 pyramid once, channels-last on the CPU
  sequence-bf16     the same under bf16 autocast
  onnxruntime       the exported ONNX graph (pairs, float32; ``--onnx``)
  compile           torch.compile of the pair forward (``--compile``: minutes on a CPU)
  cuda-graph        (CUDA) the pair forward captured once and replayed
  channels-last     (CUDA) the pair forward on channels-last tensors, float32 / bf16

each at ``--batches`` (pairs per call; 1 = live, one new frame at a time) and, on the CPU, each
of ``--threads``. Stops starting settings once ``--budget-s`` has passed (a skipped line says so).

    python benchmarks/inference.py                                  # CPU: paper, batch 1 and 8, 1 and 2 threads
    python benchmarks/inference.py --device cuda                    # GPU (H100: ~2-3 min)
    python benchmarks/inference.py --ci                             # CI size (small at 48 x 80, seconds)
    python benchmarks/inference.py --threads 1 --batches 1 --onnx --json out/cpu.jsonl
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from xvo.model import XVO, build_model, model_config
from xvo.model.runtime import (
    channels_last_weights,
    cpu_description,
    inference_context,
    resolve_precision,
    to_channels_last,
)
from xvo.stream import PairStream


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _frames(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """(n, h, w, 3) uint8: a random texture panning right plus noise, so that pairs differ."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (h, w + 4 * n, 3), dtype=np.uint8)
    shift = [base[:, 4 * k : 4 * k + w] for k in range(n)]
    return np.stack(shift) // 2 + rng.integers(0, 128, (n, h, w, 3), dtype=np.uint8)


def _pairs_tensor(net: XVO, frames: np.ndarray) -> torch.Tensor:
    x = net.prepare_frames(frames)
    return torch.cat((x[:-1], x[1:]), 1)


def _arrays(net: XVO, outs: list) -> dict[str, np.ndarray]:
    parts = [net.pair_arrays(o) for o in outs]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


# ----------------------------------------------------------------------------- runners
# Each returns a function that predicts every pair of the sequence and returns the pair arrays
# (pose6, fisher, entropy, spread), plus the number of network calls it makes.

def run_eager(net, frames, batch, device, precision="float32", channels_last=False):
    pairs = _pairs_tensor(net, frames).to(device)
    if channels_last:
        pairs = to_channels_last(pairs)

    def fn():
        outs = []
        with inference_context(device, precision), channels_last_weights(net, channels_last):
            for s in range(0, len(pairs), batch):
                outs.append(net(pairs[s : s + batch], aux=False))
        return _arrays(net, outs)
    return fn


_RELEASED: dict[str, XVO] = {}


def run_released(net, frames, batch, device, precision="float32"):
    """The released architecture at ``net``'s input size, float32 NCHW pairwise (built once)."""
    if "net" not in _RELEASED:
        torch.manual_seed(0)
        size = list(net.config.input_size)
        _RELEASED["net"] = build_model(model_config("released", overrides=[f"input_size=[{size[0]},{size[1]}]"])).to(device).eval()
    return run_eager(_RELEASED["net"], frames, batch, device, "float32")


def run_pairs(net, frames, batch, device, precision="float32"):
    a, b = frames[:-1], frames[1:]

    def fn():
        p = net.predict_pairs(a, b, batch_size=batch)
        return {"pose6": np.concatenate([p.translation, p.euler], 1), "fisher": p.fisher, "entropy": p.entropy}
    return fn


def run_sequence(net, frames, batch, device, precision="float32"):
    stream = PairStream(net, precision)  # lives across calls, as a live stream's would

    def fn():
        stream.reset()
        parts = []
        first = batch + 1  # the first push has no previous frame
        for s in [0, *range(first, len(frames), batch)]:
            p = stream.push(frames[s : s + (first if s == 0 else batch)])
            if p is not None:
                parts.append(p)
        return {"pose6": np.concatenate([np.concatenate([p.translation, p.euler], 1) for p in parts]),
                "fisher": np.concatenate([p.fisher for p in parts]),
                "entropy": np.concatenate([p.entropy for p in parts])}
    fn.close = stream.close  # the weights' layout back before the next setting
    return fn


def run_onnx(net, frames, batch, device, precision="float32", threads=1):
    import onnxruntime as ort

    from xvo.model.export import export_onnx

    tmp = Path(tempfile.mkdtemp()) / "teacher.onnx"
    export_onnx(net, tmp, preprocess=False)
    so = ort.SessionOptions()
    so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
    sess = ort.InferenceSession(str(tmp), so, providers=["CPUExecutionProvider"])
    pairs = _pairs_tensor(net, frames).numpy()

    def fn():
        t, e, f = [], [], []
        for s in range(0, len(pairs), batch):
            tr, eu, fi = sess.run(["translation", "euler", "fisher"], {"pair": pairs[s : s + batch]})[:3]
            t.append(tr)
            e.append(eu)
            f.append(fi)
        from xvo import fisher as mf

        A = torch.from_numpy(np.concatenate(f)).double()
        return {"pose6": np.concatenate([np.concatenate(t), np.concatenate(e)], 1).astype(np.float64),
                "fisher": A.numpy(), "entropy": mf.entropy(A).numpy()}
    return fn


def run_compile(net, frames, batch, device, precision="float32"):
    compiled = torch.compile(net)
    pairs = _pairs_tensor(net, frames).to(device)

    def fn():
        outs = []
        with inference_context(device, precision):
            for s in range(0, len(pairs), batch):
                outs.append(compiled(pairs[s : s + batch], aux=False))
        return _arrays(net, outs)
    return fn


def run_cuda_graph(net, frames, batch, device, precision="float32"):
    pairs = _pairs_tensor(net, frames).to(device)
    static = pairs[:batch].clone()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream), inference_context(device, precision):
        for _ in range(2):
            net(static, aux=False)
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with inference_context(device, precision), torch.cuda.graph(graph):
        out = net(static, aux=False)

    def fn():
        outs = []
        for s in range(0, len(pairs), batch):
            chunk = pairs[s : s + batch]
            static[: len(chunk)].copy_(chunk)
            graph.replay()
            keep = type(out)(pose=out.pose[: len(chunk)].clone(), fisher=out.fisher[: len(chunk)].clone(),
                             euler_unit=out.euler_unit)
            outs.append(keep)
        return _arrays(net, outs)
    return fn


# ----------------------------------------------------------------------------- driver
def accuracy(ref: dict, got: dict) -> dict:
    d = np.abs(np.asarray(got["pose6"], np.float64) - ref["pose6"])
    return {"max_abs_translation_m": float(d[:, :3].max()), "max_abs_euler_deg": float(d[:, 3:].max()),
            "max_abs_entropy_nats": float(np.abs(np.asarray(got["entropy"], np.float64) - ref["entropy"]).max())}


def measure(fn, device, repeats: int, pairs: int, calls: int) -> dict:
    t0 = time.perf_counter()
    result = fn()  # the first call: warm-up (and compilation, capture, export)
    _sync(device)
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        _sync(device)
        ts.append(time.perf_counter() - t)
    sec = statistics.median(ts)
    return {"first_call_s": round(first, 3), "seconds_per_pair": round(sec / pairs, 5),
            "pairs_per_s": round(pairs / sec, 3), "latency_ms": round(1e3 * sec / calls, 2),
            "runs": repeats, "spread_s": [round(t, 3) for t in ts]}, result


def settings(device: torch.device, args) -> list[tuple[str, str, object]]:
    # the released architecture only at its own input size (its ViT's patch grid is fixed)
    released = [("released", "float32", run_released)] if net_size(args) == tuple(model_config("released").input_size) else []
    out = [*released, ("eager-nchw", "float32", run_eager),
           ("default", resolve_precision("auto", device, net_size(args)), run_sequence),
           ("pairs", "float32", run_pairs), ("sequence", "float32", run_sequence), ("sequence-bf16", "bf16", run_sequence)]
    if device.type == "cuda":
        out += [("channels-last", "float32", lambda *a, **k: run_eager(*a, **k, channels_last=True)),
                ("channels-last-bf16", "bf16", lambda *a, **k: run_eager(*a, **k, channels_last=True)),
                ("eager-bf16", "bf16", run_eager),
                ("cuda-graph", "float32", run_cuda_graph), ("cuda-graph-bf16", "bf16", run_cuda_graph)]
    if args.onnx and device.type == "cpu":
        out.append(("onnxruntime", "float32", run_onnx))
    if args.compile:
        out += [("compile", "float32", run_compile), ("compile-bf16", "bf16", run_compile)]
    if args.only:
        out = [s for s in out if s[0] in args.only or s[0] == "eager-nchw"]  # the reference stays
    return out


def net_size(args) -> tuple[int, int]:
    return tuple(args.input_size) if args.input_size else tuple(model_config(args.config).input_size)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", default="paper")
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"), help="override the config's input size")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8], help="pairs per call")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="CPU torch threads (one run each)")
    p.add_argument("--frames", type=int, default=0, help="sequence length (default: max batch + 2, at least 4)")
    p.add_argument("--repeats", type=int, default=2, help="timed runs after the first (median)")
    p.add_argument("--onnx", action="store_true", help="also ONNX Runtime (CPU; exports the graph first)")
    p.add_argument("--compile", action="store_true", help="also torch.compile (minutes on a CPU)")
    p.add_argument("--only", nargs="+", metavar="SETTING", help="these settings (and the reference)")
    p.add_argument("--budget-s", type=float, default=270.0, help="start no setting after this many seconds")
    p.add_argument("--ci", action="store_true", help="CI size: small config at 48 x 80, batches 1 2, 1 thread, 1 run")
    p.add_argument("--json", help="also append the lines to this file")
    args = p.parse_args(argv)
    if args.ci:
        args.config, args.input_size, args.batches, args.threads, args.repeats = "small", [48, 80], [1, 2], [1], 1
    device = torch.device(args.device)
    overrides = [f"input_size=[{args.input_size[0]},{args.input_size[1]}]"] if args.input_size else None
    cfg = model_config(args.config, overrides=overrides)
    torch.manual_seed(0)
    net = build_model(cfg).to(device).eval()
    h, w = cfg.input_size
    n_frames = args.frames or max(4, max(args.batches) + 2)
    frames = _frames(n_frames, h, w)
    n_pairs = n_frames - 1
    start = time.perf_counter()
    sink = open(args.json, "a") if args.json else None  # noqa: SIM115 - closed below

    def emit(row: dict) -> None:
        line = json.dumps(row)
        print(line, flush=True)
        if sink:
            sink.write(line + "\n")

    info = {"info": True, "torch": torch.__version__, "device": str(device), "config": cfg.name,
            "input_size": [h, w], "frames": n_frames, "cpu": cpu_description(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "machine": platform.machine(), "processor": platform.processor() or platform.uname().machine,
            "gpu": torch.cuda.get_device_name(device) if device.type == "cuda" else None,
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "load": list(__import__("os").getloadavg())}
    emit(info)
    threads_list = args.threads if device.type == "cpu" else [torch.get_num_threads()]
    try:
        for threads in threads_list:
            torch.set_num_threads(threads)
            for batch in args.batches:
                ref = released = None
                for name, precision, runner in settings(device, args):
                    row = {"setting": name, "precision": precision, "batch": batch, "threads": threads,
                           "device": str(device), "config": cfg.name, "input_size": [h, w], "pairs": n_pairs}
                    if time.perf_counter() - start > args.budget_s:
                        emit({**row, "skipped": f"time budget {args.budget_s:g} s spent"})
                        continue
                    try:
                        kw = {"threads": threads} if runner is run_onnx else {}
                        fn = runner(net, frames, batch, device, precision=precision, **kw)
                        calls = -(-n_pairs // batch)
                        try:
                            timing, result = measure(fn, device, args.repeats, n_pairs, calls)
                        finally:
                            getattr(fn, "close", lambda: None)()
                        row.update(timing)
                        if name == "eager-nchw":
                            ref = result
                        if name == "released":
                            released = timing["seconds_per_pair"]
                        elif ref is not None:
                            row.update(accuracy(ref, result))
                        if released is not None and name != "released":
                            row["speedup_vs_released"] = round(released / timing["seconds_per_pair"], 3)
                    except Exception as e:  # noqa: BLE001 - one failing backend must not end the run
                        row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
                    emit(row)
    finally:
        if sink:
            sink.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
