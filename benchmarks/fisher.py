"""Benchmark ``xvo.fisher``: speed and accuracy of log c, against the released code's method.

The peer is the normaliser the XVO release uses (after Mohlin et al. 2020): the trapezoid
rule with N = 512 points on u in [-1, 1] and the Abramowitz-Stegun 9.8.1-9.8.4 polynomial
approximations of the scaled Bessel functions, log c from one integral and its gradient from
three more (re-implemented here from that description; the spec quotes its bias, which the
script reproduces). Accuracy is measured against ../shared/data/fisher_vectors.json.

    .venv/bin/python benchmarks/fisher.py [--threads 2] [--batch 4096] [--repeat 50] [--device cpu]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from xvo import fisher as mf  # noqa: E402

# ----------------------------------------------------------------------------- the peer


def _as_i0e(x: torch.Tensor) -> torch.Tensor:
    """exp(-|x|) I0(x), Abramowitz-Stegun 9.8.1 / 9.8.2 (|error| ~ 2e-7 relative)."""
    ax = x.abs()
    t = ax / 3.75
    small = torch.zeros_like(ax)
    for c in (0.0045813, 0.0360768, 0.2659732, 1.2067492, 3.0899424, 3.5156229, 1.0):
        small = small * t * t + c
    u = 3.75 / ax.clamp(min=3.75)
    large = torch.zeros_like(ax)
    for c in (0.00392377, -0.01647633, 0.02635537, -0.02057706, 0.00916281, -0.00157565, 0.00225319, 0.01328592,
              0.39894228):
        large = large * u + c
    return torch.where(ax < 3.75, small * torch.exp(-ax), large / torch.sqrt(ax.clamp(min=3.75)))


def _as_i1e(x: torch.Tensor) -> torch.Tensor:
    """exp(-|x|) I1(x), Abramowitz-Stegun 9.8.3 / 9.8.4."""
    ax = x.abs()
    t = ax / 3.75
    small = torch.zeros_like(ax)
    for c in (0.00032411, 0.00301532, 0.02658733, 0.15084934, 0.51498869, 0.87890594, 0.5):
        small = small * t * t + c
    u = 3.75 / ax.clamp(min=3.75)
    large = torch.zeros_like(ax)
    for c in (-0.00420059, 0.01787654, -0.02895312, 0.02282967, -0.01031555, 0.00163801, -0.00362018, -0.03988024,
              0.39894228):
        large = large * u + c
    return torch.sign(x) * torch.where(ax < 3.75, ax * small * torch.exp(-ax), large / torch.sqrt(ax.clamp(min=3.75)))


class PeerLogC(torch.autograd.Function):
    """log c with the released code's scheme: c = 1/2 int_-1^1 I0(f1 (1-u)) I0(f2 (1+u)) e^{(s3 + s2)(u-1)} du
    times exp(s1 + s2 + s3) [scaled], f1 = (s1 - s2)/2, f2 = (s1 + s2)/2, trapezoid with N points."""

    N = 512

    @staticmethod
    def _integrals(s: torch.Tensor, grad: bool):
        n = PeerLogC.N
        u = torch.linspace(-1.0, 1.0, n, dtype=s.dtype, device=s.device)
        w = torch.full((n,), 2.0 / (n - 1), dtype=s.dtype, device=s.device)
        w[0] = w[-1] = 1.0 / (n - 1)
        s1, s2, s3 = s.unbind(-1)
        a1 = (0.5 * (s1 - s2))[:, None] * (1 - u)
        a2 = (0.5 * (s1 + s2))[:, None] * (1 + u)
        e3 = torch.exp((s2 + s3)[:, None] * (u - 1))
        i01, i02 = _as_i0e(a1), _as_i0e(a2)
        g = i01 * i02 * e3
        z = 0.5 * (g @ w)
        if not grad:
            return z, None
        d1 = (_as_i1e(a1) - i01) * i02 * e3 * ((1 - u) / 2) + i01 * (_as_i1e(a2) - i02) * e3 * ((1 + u) / 2)
        d2 = -(_as_i1e(a1) - i01) * i02 * e3 * ((1 - u) / 2) + i01 * (_as_i1e(a2) - i02) * e3 * ((1 + u) / 2) + g * (u - 1)
        d3 = g * (u - 1)
        dz = 0.5 * torch.stack([d1 @ w, d2 @ w, d3 @ w], -1)
        return z, 1.0 + dz / z[:, None]

    @staticmethod
    def forward(ctx, s):  # type: ignore[override]
        z, grad = PeerLogC._integrals(s, ctx.needs_input_grad[0])
        ctx.save_for_backward(grad)
        return s.sum(-1) + torch.log(z)

    @staticmethod
    def backward(ctx, go):  # type: ignore[override]
        (grad,) = ctx.saved_tensors
        return go[:, None] * grad


# ----------------------------------------------------------------------------- measurement


def _time(fn, repeat: int, device: str) -> tuple[float, float]:
    """(min, median) milliseconds of fn() over `repeat` runs after 3 warm-ups."""
    for _ in range(3):
        fn()
    out = []
    for _ in range(repeat):
        if device != "cpu":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device != "cpu":
            torch.cuda.synchronize()
        out.append((time.perf_counter() - t0) * 1e3)
    return min(out), statistics.median(out)


def _sorted_s(batch: int, high: float, dtype, device, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    s = torch.sort(torch.rand(batch, 3, generator=g, dtype=torch.float64) * high, dim=-1, descending=True).values
    return s.to(dtype=dtype, device=device)


def _logc_and_grad(fn, s: torch.Tensor):
    def run():
        x = s.detach().requires_grad_(True)
        fn(x).sum().backward()
        return x.grad

    return run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--repeat", type=int, default=50)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--data", type=Path, default=ROOT.parent / "shared" / "data")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    ap.add_argument("--no-peer", action="store_true", help="skip the (slow) peer timings")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    dev = args.device
    res: dict[str, object] = {"threads": args.threads, "batch": args.batch, "device": dev, "torch": torch.__version__}

    print(f"torch {torch.__version__}, {args.threads} threads, device {dev}, batch {args.batch}")
    print("\n== speed: log c + gradient (forward + backward), ms (min / median) ==")
    for dtype in (torch.float32, torch.float64):
        for label, high in (("s ~ U(0, 50)", 50.0), ("s ~ U(0, 1e4)", 1e4)):
            s = _sorted_s(args.batch, high, dtype, dev)
            ours = _time(_logc_and_grad(mf.log_normalizer, s), args.repeat, dev)
            key = f"{str(dtype)[6:]} {label}"
            line = f"  {key:24s} xvo.fisher {ours[0]:7.2f} / {ours[1]:7.2f}"
            res[f"speed {key}"] = {"xvo_ms": ours}
            if not args.no_peer:
                peer = _time(_logc_and_grad(PeerLogC.apply, s), max(3, args.repeat // 10), dev)
                res[f"speed {key}"]["peer_ms"] = peer
                line += f"    peer (512-pt trapezoid) {peer[0]:7.2f} / {peer[1]:7.2f}"
            print(line)
    A = torch.randn(args.batch, 3, 3, generator=torch.Generator().manual_seed(1)).mul(8.0).to(dev)
    R = mf.mode(torch.randn(args.batch, 3, 3, generator=torch.Generator().manual_seed(2)).to(dev))

    def loss_step():
        a = A.detach().requires_grad_(True)
        mf.nll(a, R).mean().backward()

    t = _time(loss_step, args.repeat, dev)
    res["speed nll float32 (svd + log c + backward)"] = t
    print(f"  nll float32, SVD + log c + backward: {t[0]:.2f} / {t[1]:.2f}")
    h = _time(lambda: mf.entropy(A), args.repeat, dev)
    res["speed entropy float32"] = h
    print(f"  entropy float32 (SVD + integrals):  {h[0]:.2f} / {h[1]:.2f}")

    ref_path = args.data / "fisher_vectors.json"
    if ref_path.exists():
        cases = json.loads(ref_path.read_text())["cases"]
        print(f"\n== accuracy against {ref_path.name} (max abs error over {len(cases)} cases) ==")
        for dtype in (torch.float32, torch.float64):
            s = torch.tensor([c["s"] for c in cases], dtype=dtype, device=dev)
            lc_ref = torch.tensor([c["log_c"] for c in cases], dtype=torch.float64)
            g_ref = torch.tensor([c["grad_log_c"] for c in cases], dtype=torch.float64)
            h_ref = torch.tensor([c["entropy"] for c in cases], dtype=torch.float64)
            for name, fn in (("xvo.fisher", mf.log_normalizer), ("peer", PeerLogC.apply)):
                x = s.detach().requires_grad_(True)
                lc = fn(x)
                lc.sum().backward()
                lc64, g64 = lc.detach().double().cpu(), x.grad.double().cpu()
                h64 = lc64 - (s.double().cpu() * g64).sum(-1)  # peer's only way; ours below
                if name == "xvo.fisher":
                    h64 = mf.entropy_from_singular_values(s).double().cpu()
                e = {"log_c": float((lc64 - lc_ref).abs().max()), "grad": float((g64 - g_ref).abs().max()),
                     "entropy": float((h64 - h_ref).abs().max())}
                res[f"accuracy {name} {str(dtype)[6:]}"] = e
                print(f"  {name:10s} {str(dtype)[6:]:8s} log c {e['log_c']:.2e}  grad {e['grad']:.2e}  entropy {e['entropy']:.2e}")
        s = torch.tensor([[20.0] * 3, [500.0] * 3], dtype=torch.float64)
        bias = (PeerLogC.apply(s) - mf.log_normalizer(s)).tolist()
        res["peer bias log c at 20I, 500I"] = bias
        print(f"  peer bias of log c: {bias[0]:+.2e} at s = (20, 20, 20), {bias[1]:+.3f} at (500, 500, 500)")
    s_star = torch.full((1, 3), 20.559122, dtype=torch.float64)
    print(f"\nH(20.559122 I) = {float(mf.entropy_from_singular_values(s_star)):.7f} (TAU_U = {mf.TAU_U})")
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
