"""Benchmark of ``sgloc_colmap.render.rasterize``: backends side by side, printed as a markdown table.

Scene (``sgloc_colmap.render.synthetic.random_scene``): N Gaussians spread over the view frustum at depths 2..8,
log-normal anisotropic scales calibrated so that a pixel sees ``--overlap`` Gaussians with alpha >= 1/255 on
average (default 30: tens, as in trained 3DGS scenes), opacities sigmoid(N(0, 1.5)), D random feature channels.
The loss for forward+backward is a random linear function of the rendered colours and alphas, with gradients
for every input including ``viewmats`` (with ``--fixed-cameras`` every input but ``viewmats``: a mapping's training
render). Times are the best of ``--repeats`` runs (each measurement stops early
after ``--budget`` seconds); peak memory is the rise of the process' peak RSS during one forward+backward.
The numba JIT time is measured separately, in fresh subprocesses (cold and warm on-disk cache).

    python -m benchmarks.render                  # N in 10k/50k/200k x 320x240/640x480 x D in 3/19
    python -m benchmarks.render --quick          # 10k and 50k at 320x240, D=19
    python -m benchmarks.render --n 50000 --res 320x240 --channels 19 --backends cpu
    python -m benchmarks.render --quick --threads 1 --clock cpu   # core-seconds: robust on a loaded machine
    python -m benchmarks.render --quick --fixed-cameras           # no gradient to the cameras, as in training
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from typing import Callable, Optional

import numba
import torch

from sgloc_colmap.render import rasterize
from sgloc_colmap.render.synthetic import Scene, mean_overlap, random_scene


def _rss_kb(field: str) -> Optional[int]:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_rss() -> bool:
    """Give freed heap memory back to the OS, then reset VmHWM to the current RSS (Linux); False elsewhere."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)  # else memory freed by earlier runs hides this run's peak
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:  # also what ctypes raises when there is no glibc
        return False


def _step(scene: Scene, backend: str, backward: bool, weights: Optional[tuple] = None,
          fixed_cameras: bool = False) -> None:
    params = {k: v.detach().requires_grad_(backward and not (fixed_cameras and k == "viewmats"))
              for k, v in scene.params().items()}
    colors, alphas, _ = rasterize(params["means"], params["quats"], params["scales"], params["opacities"],
                                  params["colors"], params["viewmats"], scene.Ks, scene.width, scene.height,
                                  backend=backend)
    if backward:
        w_c, w_a = weights
        ((colors * w_c).sum() + (alphas * w_a).sum()).backward()
    if colors.is_cuda:
        torch.cuda.synchronize()


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def _best_time(fn: Callable[[], None], repeats: int, budget: float, clock: str) -> float:
    """Best of ``repeats`` runs in seconds of ``clock``, stopping once ``budget`` seconds have been spent."""
    best, spent = float("inf"), 0.0
    timer = CLOCKS[clock]
    for _ in range(repeats):
        start = timer()
        fn()
        elapsed = timer() - start
        best, spent = min(best, elapsed), spent + elapsed
        if spent > budget:
            break
    return best


def _peak_mb(fn: Callable[[], None], device: torch.device) -> Optional[float]:
    """Peak memory that ``fn`` adds: GPU memory on CUDA, the process' resident memory on CPU."""
    if device.type == "cuda":
        torch.cuda.synchronize()
        before = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        fn()
        return (torch.cuda.max_memory_allocated() - before) / 2**20
    if not _reset_peak_rss():
        return None
    before = _rss_kb("VmRSS")
    fn()
    return (_rss_kb("VmHWM") - before) / 1024.0


def measure(scene: Scene, backend: str, repeats: int, budget: float, clock: str = "wall",
            fixed_cameras: bool = False) -> dict[str, Optional[float]]:
    """Forward and forward+backward seconds, and forward+backward peak memory (MB), of one backend."""
    gen = torch.Generator().manual_seed(0)
    shape = (scene.viewmats.shape[0], scene.height, scene.width)
    weights = (torch.randn(*shape, scene.colors.shape[-1], generator=gen).to(scene.means),
               torch.randn(*shape, 1, generator=gen).to(scene.means))
    forward = _best_time(lambda: _step(scene, backend, False), repeats, budget, clock)
    both = _best_time(lambda: _step(scene, backend, True, weights, fixed_cameras), repeats, budget, clock)
    peak = _peak_mb(lambda: _step(scene, backend, True, weights, fixed_cameras), scene.means.device)
    return {"fwd": forward, "fwd_bwd": both, "peak_mb": peak}


def first_call_seconds(cold_cache: bool) -> dict[str, float]:
    """First and second forward+backward of the cpu backend in a fresh process (cold: empty numba cache)."""
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as cache:
        if cold_cache:
            env["NUMBA_CACHE_DIR"] = cache
        out = subprocess.run([sys.executable, __file__, "--first-call-probe"], env=env, check=True,
                             capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _first_call_probe() -> None:
    scene = random_scene(2000, 64, 48, channels=3)
    weights = (torch.ones(1, 48, 64, 3), torch.ones(1, 48, 64, 1))
    times = []
    for _ in range(2):
        start = time.perf_counter()
        _step(scene, "cpu", True, weights)
        times.append(time.perf_counter() - start)
    print(json.dumps({"first": times[0], "second": times[1]}))


def _fmt_ms(seconds: Optional[float]) -> str:
    return "-" if seconds is None else f"{seconds * 1e3:.0f}" if seconds >= 0.1 else f"{seconds * 1e3:.1f}"


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(
    ns: list[int],
    resolutions: list[tuple[int, int]],
    channels: list[int],
    backends: list[str],
    repeats: int = 20,
    budget: float = 5.0,
    overlap: float = 30.0,
    jit: bool = True,
    clock: str = "wall",
    fixed_cameras: bool = False,
) -> list[dict]:
    """Run the grid and print the markdown tables; returns one row dict per (N, resolution, D)."""
    device = "cuda" if "cuda" in backends else "cpu"
    load_start = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    numba_info = ""
    if "cpu" in backends:
        _warm_numba()
        numba_info = f", numba {numba.__version__} ({numba.get_num_threads()} threads, {numba.threading_layer()} layer)"
    print(f"# sgloc_colmap.render benchmark\n\n{_cpu_name()}, {os.cpu_count()} logical cores; "
          f"torch {torch.__version__} ({torch.get_num_threads()} threads){numba_info}, "
          f"python {platform.python_version()}.")
    if device == "cuda":
        print(f"GPU: {torch.cuda.get_device_name()}; the torch backend runs on the GPU too.")
    unit = "wall-clock ms" if clock == "wall" else "ms of process CPU time (all threads added up)"
    grads = "every input but viewmats" if fixed_cameras else "every input including viewmats"
    print(f"Scene: random_scene, overlap {overlap:g} Gaussians/pixel (alpha >= 1/255); times in {unit}, best of "
          f"{repeats} (or of the runs within {budget:g} s); forward+backward with gradients to {grads}.\n")
    if jit and "cpu" in backends:
        cold, warm = first_call_seconds(True), first_call_seconds(False)
        print(f"numba JIT, cpu backend, float32 (fresh process, 2k Gaussians at 64x48): first forward+backward "
              f"{cold['first']:.1f} s with a cold cache (compilation), {warm['first']:.2f} s with the on-disk "
              f"cache, then {warm['second'] * 1e3:.0f} ms. Not included below.\n")

    cols = ["N", "image", "D", "overlap", "alpha"]
    for b in backends:
        cols += [f"{b} fwd", f"{b} fwd+bwd", f"{b} peak MB"]
    ratio = len(backends) >= 2
    if ratio:
        cols += [f"fwd {backends[0]}/{backends[1]}", f"fwd+bwd {backends[0]}/{backends[1]}"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    rows = []
    for width, height in resolutions:
        for n in ns:
            for d in channels:
                scene = random_scene(n, width, height, channels=d, overlap=overlap, device=device)
                with torch.no_grad():
                    _, alphas, _ = rasterize(*scene.args(), backend=backends[-1])
                row = {"n": n, "width": width, "height": height, "channels": d,
                       "overlap": mean_overlap(scene), "mean_alpha": float(alphas.mean())}
                for b in backends:
                    row[b] = measure(scene, b, repeats, budget, clock, fixed_cameras)
                cells = [f"{n // 1000}k" if n % 1000 == 0 and n else str(n), f"{width}x{height}", str(d),
                         f"{row['overlap']:.0f}", f"{row['mean_alpha']:.2f}"]
                for b in backends:
                    r = row[b]
                    cells += [_fmt_ms(r["fwd"]), _fmt_ms(r["fwd_bwd"]),
                              "-" if r["peak_mb"] is None else f"{r['peak_mb']:.0f}"]
                if ratio:
                    a, c = row[backends[0]], row[backends[1]]
                    cells += [f"{a['fwd'] / c['fwd']:.0f}x", f"{a['fwd_bwd'] / c['fwd_bwd']:.0f}x"]
                print("| " + " | ".join(cells) + " |", flush=True)
                rows.append(row)
    load_end = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n1-minute load average: {load_start:.1f} at start, {load_end:.1f} at end "
          f"(other processes competing for the cores slow every column).")
    return rows


def _warm_numba() -> None:
    """One tiny cpu forward+backward: loads (or compiles) both kernels before anything is timed."""
    scene = random_scene(10, 8, 8)
    _step(scene, "cpu", True, (torch.ones(1, 8, 8, 3), torch.ones(1, 8, 8, 1)))


def _resolution(text: str) -> tuple[int, int]:
    width, height = text.lower().split("x")
    return int(width), int(height)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, nargs="+", default=[10_000, 50_000, 200_000], help="Gaussian counts")
    parser.add_argument("--res", type=_resolution, nargs="+", default=[(320, 240), (640, 480)],
                        help="image sizes WxH")
    parser.add_argument("--channels", type=int, nargs="+", default=[3, 19], help="feature channels D")
    parser.add_argument("--backends", nargs="+", default=["torch", "cpu"], choices=["torch", "cpu", "cuda"],
                        help="backends to compare; the ratio columns divide the first by the second")
    parser.add_argument("--repeats", type=int, default=20, help="most runs per measurement (best one counts)")
    parser.add_argument("--budget", type=float, default=5.0, help="seconds per measurement before stopping early")
    parser.add_argument("--overlap", type=float, default=30.0, help="mean Gaussians per pixel")
    parser.add_argument("--quick", action="store_true", help="10k and 50k at 320x240, D=19")
    parser.add_argument("--threads", type=int, help="torch and numba threads (default: their defaults)")
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="wall-clock time, or process CPU time (robust when other processes load the machine)")
    parser.add_argument("--no-jit", action="store_true", help="skip the JIT timing subprocesses")
    parser.add_argument("--fixed-cameras", action="store_true",
                        help="no gradient to viewmats in forward+backward (a mapping's training render)")
    parser.add_argument("--first-call-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.first_call_probe:
        _first_call_probe()
        sys.exit(0)
    if args.quick:
        args.n, args.res, args.channels = [10_000, 50_000], [(320, 240)], [19]
    if args.threads:
        torch.set_num_threads(args.threads)
        numba.set_num_threads(args.threads)
    main(args.n, args.res, args.channels, args.backends, args.repeats, args.budget, args.overlap, not args.no_jit,
         args.clock, args.fixed_cameras)
