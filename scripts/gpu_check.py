"""Every CUDA path of dgfusion checked in one call: ``bash scripts/gpu_check.sh [--dry-run]``.

Steps (each one a row of the JSON written to ``--out``, with its status, seconds and details):

1. ``environment``: torch, CUDA, the device, the CPU and the Rust kernels' SIMD path.
2. ``gpu_tests``: the tests marked ``gpu`` (``pytest -m gpu``).
3. ``parity``: the CUDA BEV pool, the IGPE scatter (forward and gradients) and a
   sparse convolution (spconv) equal to the CPU result on the same input.
4. ``train_small`` / ``train_paper``: a few training steps of ``dgfusion_small`` and
   ``dgfusion_paper`` on synthetic data with AMP (the loss finite, the memory peak).
5. ``evaluate`` / ``predict`` with the ``dgfusion_small`` checkpoint of step 4.
6. ``ddp``: ``torchrun --nproc_per_node 1`` training (NCCL on CUDA).
7. ``profile``: ``dgfusion profile dgfusion_paper`` (``--profile-config``) beside the paper's latency table.

``--dry-run`` runs the same steps on the CPU (gloo for DDP; no AMP); the CUDA-only
steps (2, 3) are listed as skipped. A failing step does not stop the others; the exit
status is 1 when any step failed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any, Callable

REPO = Path(__file__).resolve().parents[1]

# The paper's per-component latency (RTX 3090, ms; Table of the implementation section).
PAPER_LATENCY_MS = {"BEVFusion": 139.6, "DGFusion": 219.9, "IFG": 83.1, "DIPM": 0.2}


class Skipped(Exception):
    """A step that does not apply on this device."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dry-run", action="store_true", help="the same steps on the CPU; CUDA-only steps skipped")
    parser.add_argument("--out", default="gpu_check_out", help="folder for gpu_check.json and the runs (default: gpu_check_out)")
    parser.add_argument("--steps", type=int, default=3, help="training steps per model (default: 3)")
    parser.add_argument("--only", help="comma-separated step names to run (default: all)")
    parser.add_argument("--profile-config", default="dgfusion_paper", help="config of the profile step (default: dgfusion_paper)")
    args = parser.parse_args(argv)

    import torch

    device = "cpu" if args.dry_run else "cuda"
    if device == "cuda" and not torch.cuda.is_available():
        print("gpu_check: no CUDA device; run with --dry-run to check the steps on the CPU", file=sys.stderr)
        return 2
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(device=device, out=out, steps=args.steps, profile_config=args.profile_config)
    steps: list[tuple[str, Callable[[Context], dict[str, Any]]]] = [
        ("environment", step_environment),
        ("gpu_tests", step_gpu_tests),
        ("parity", step_parity),
        ("train_small", lambda c: step_train(c, "dgfusion_small")),
        ("train_paper", lambda c: step_train(c, "dgfusion_paper")),
        ("evaluate", step_evaluate),
        ("predict", step_predict),
        ("ddp", step_ddp),
        ("profile", step_profile),
    ]
    wanted = set(args.only.split(",")) if args.only else None
    results: dict[str, Any] = {"device": device, "dry_run": args.dry_run, "steps": {}}
    for name, fn in steps:
        if wanted is not None and name not in wanted:
            continue
        results["steps"][name] = run_step(name, fn, ctx)
        (out / "gpu_check.json").write_text(json.dumps(results, indent=2, default=str))
    failed = [n for n, r in results["steps"].items() if r["status"] == "failed"]
    print(f"gpu_check: {len(results['steps'])} steps, failed: {', '.join(failed) or 'none'}; {out / 'gpu_check.json'}")
    return 1 if failed else 0


class Context:
    """What the steps share: the device, the output folder, the synthetic data, the small checkpoint."""

    def __init__(self, device: str, out: Path, steps: int, profile_config: str = "dgfusion_paper"):
        self.device, self.out, self.steps, self.profile_config = device, out, steps, profile_config
        self._data: Path | None = None
        self.small_checkpoint: Path | None = None

    @property
    def cuda(self) -> bool:
        return self.device == "cuda"

    def data(self) -> Path:
        """A small synthetic nuScenes-format set, made once; images at the paper's input size."""
        if self._data is None:
            from dgfusion.data.synthetic import make_dataset

            self._data = make_dataset(self.out / "data", scenes=2, samples_per_scene=2, seed=0,
                                      image_size=(256, 704), overwrite=True)
        return self._data


def run_step(name: str, fn: Callable[[Context], dict[str, Any]], ctx: Context) -> dict[str, Any]:
    print(f"gpu_check: {name} ...", flush=True)
    start = time.perf_counter()
    try:
        details, status = fn(ctx), "ok"
    except Skipped as why:
        details, status = {"reason": str(why)}, "skipped"
    except Exception as exc:  # a failed step is reported and the others still run
        details, status = {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()[-4000:]}, "failed"
    seconds = time.perf_counter() - start
    print(f"gpu_check: {name} {status} in {seconds:.1f} s {json.dumps(details, default=str)[:600]}", flush=True)
    return {"status": status, "seconds": round(seconds, 2), **details}


# --------------------------------------------------------------------------- steps


def step_environment(ctx: Context) -> dict[str, Any]:
    import torch

    from dgfusion import ops

    info: dict[str, Any] = {
        "python": platform.python_version(), "torch": torch.__version__, "cuda": torch.version.cuda,
        "cpu": _cpu_model(), "cpu_count": os.cpu_count(),
    }
    if hasattr(ops, "simd_path"):
        info["simd_path"] = ops.simd_path()
    if ctx.cuda:
        info["device_name"] = torch.cuda.get_device_name()
        info["device_memory_gib"] = round(torch.cuda.get_device_properties(0).total_memory / 2**30, 1)
    return info


def step_gpu_tests(ctx: Context) -> dict[str, Any]:
    if not ctx.cuda:
        raise Skipped("CUDA-only: the tests marked gpu")
    proc = _run([sys.executable, "-m", "pytest", "-q", "-m", "gpu", "-p", "no:cacheprovider", str(REPO / "tests")], timeout=240)
    summary = proc.stdout.strip().splitlines()[-1] if proc.stdout.strip() else ""
    if proc.returncode != 0:
        raise RuntimeError(f"pytest -m gpu exited {proc.returncode}: {summary} {proc.stdout[-2000:]}")
    return {"summary": summary}


def step_parity(ctx: Context) -> dict[str, Any]:
    """CUDA against CPU on the same inputs: BEV pool, IGPE scatter (with gradients), spconv."""
    if not ctx.cuda:
        raise Skipped("CUDA-only: compares CUDA with the CPU")
    import torch

    from dgfusion.models.camera.bev_pool import bev_pool
    from dgfusion.ops import four_neighbour_scatter

    g = torch.Generator().manual_seed(0)
    diffs: dict[str, float] = {}
    geom = torch.rand(1, 6, 8, 16, 22, 3, generator=g) * torch.tensor([108.0, 108.0, 20.0]) - torch.tensor([54.0, 54.0, 10.0])
    feats = torch.rand(1, 6, 8, 16, 22, 16, generator=g)
    bounds = ([-54.0, 54.0, 0.6], [-54.0, 54.0, 0.6], [-10.0, 10.0, 20.0])
    diffs["bev_pool"] = _max_diff(bev_pool(geom, feats, *bounds), bev_pool(geom.cuda(), feats.cuda(), *bounds))

    def scatter(device: str) -> list[torch.Tensor]:
        gen = torch.Generator().manual_seed(1)
        bev = torch.rand(32, 40, 40, generator=gen).to(device).requires_grad_(True)
        rows = (torch.rand(500, generator=gen) * 39).to(device)
        cols = (torch.rand(500, generator=gen) * 39).to(device)
        f = torch.rand(500, 32, generator=gen).to(device).requires_grad_(True)
        w = torch.rand(500, generator=gen).to(device).requires_grad_(True)
        out = four_neighbour_scatter(bev, rows, cols, f, w)
        out.square().sum().backward()
        return [out, bev.grad, f.grad, w.grad]

    for label, a, b in zip(("scatter", "scatter_grad_bev", "scatter_grad_features", "scatter_grad_weights"),
                           scatter("cpu"), scatter("cuda")):
        diffs[label] = _max_diff(a, b)
    diffs.update(_spconv_parity())
    bad = {k: v for k, v in diffs.items() if not v <= 1e-4}
    if bad:
        raise RuntimeError(f"CUDA differs from the CPU (max abs, relative to the largest value): {bad}")
    return {"max_rel_diff": diffs}


def _spconv_parity() -> dict[str, float]:
    import torch

    try:
        import spconv.pytorch as spconv
    except ImportError as exc:
        raise RuntimeError(f"spconv is not importable: {exc}") from exc
    g = torch.Generator().manual_seed(2)
    coords = torch.unique(torch.randint(0, 24, (3000, 3), generator=g), dim=0)
    coords = torch.cat([torch.zeros(len(coords), 1, dtype=torch.long), coords], 1).int()
    feats = torch.rand(len(coords), 16, generator=g)
    conv = spconv.SparseSequential(
        spconv.SubMConv3d(16, 32, 3, padding=1, bias=False, indice_key="s1"),
        spconv.SparseConv3d(32, 32, 3, stride=2, padding=1, bias=False),
    )
    out = {}
    for device in ("cpu", "cuda"):
        net = conv.to(device)
        x = spconv.SparseConvTensor(feats.to(device), coords.to(device), [24, 24, 24], 1)
        out[device] = net(x).dense()
    return {"spconv": _max_diff(out["cpu"], out["cuda"])}


def step_train(ctx: Context, config: str) -> dict[str, Any]:
    import torch

    from dgfusion.config import get_config
    from dgfusion.engine.train import train

    cfg = get_config(config)
    work = ctx.out / f"train_{config}"
    if ctx.cuda:
        torch.cuda.reset_peak_memory_stats()
    result = train(cfg, ctx.data(), work, split="all", max_steps=ctx.steps, batch_size=1, device=ctx.device,
                   workers=0, overwrite=True, progress=False)
    if not result.losses or not all(math.isfinite(v) for v in result.losses):
        raise RuntimeError(f"losses not finite: {result.losses}")
    if config == "dgfusion_small":
        ctx.small_checkpoint = result.checkpoint
    peak = (torch.cuda.max_memory_allocated() / 2**20 if ctx.cuda
            else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    return {"steps": result.step, "losses": [round(v, 4) for v in result.losses],
            "amp": bool(cfg.train.amp and ctx.cuda), "amp_dtype": cfg.train.amp_dtype if ctx.cuda else None,
            "memory_peak_mib": round(peak, 1),
            "memory_kind": "torch.cuda.max_memory_allocated" if ctx.cuda else "process peak RSS"}


def _small_checkpoint(ctx: Context) -> Path:
    if ctx.small_checkpoint is None:
        step_train(ctx, "dgfusion_small")
    assert ctx.small_checkpoint is not None
    return ctx.small_checkpoint


def step_evaluate(ctx: Context) -> dict[str, Any]:
    from dgfusion.config import get_config
    from dgfusion.engine.evaluate import evaluate

    summary = evaluate(get_config("dgfusion_small"), _small_checkpoint(ctx), ctx.data(), out_dir=ctx.out / "eval",
                       eval_set="val", device=ctx.device, progress=False)
    if not math.isfinite(summary["mean_ap"]):
        raise RuntimeError(f"mAP not finite: {summary['mean_ap']}")
    return {"mean_ap": summary["mean_ap"], "nd_score": summary["nd_score"]}


def step_predict(ctx: Context) -> dict[str, Any]:
    from dgfusion.config import get_config
    from dgfusion.engine.predict import predict

    dets = predict(get_config("dgfusion_small"), _small_checkpoint(ctx), ctx.data(), split="val", device=ctx.device)
    boxes = [len(d.boxes) for d in dets]
    if not dets:
        raise RuntimeError("predict returned no samples")
    return {"samples": len(dets), "boxes_per_sample": boxes}


def step_ddp(ctx: Context) -> dict[str, Any]:
    work = ctx.out / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "1", "-m", "dgfusion",
           "train", "dgfusion_small", "--data-root", str(ctx.data()), "--split", "all", "--work-dir", str(work),
           "--max-steps", str(ctx.steps), "--batch-size", "1", "--device", ctx.device, "--workers", "0",
           "--overwrite", "--no-progress"]
    proc = _run(cmd, timeout=240)
    if proc.returncode != 0:
        raise RuntimeError(f"torchrun exited {proc.returncode}: {proc.stdout[-2000:]}")
    losses = [json.loads(line).get("loss") for line in (work / "log.jsonl").read_text().splitlines() if line.strip()]
    return {"backend": "nccl" if ctx.cuda else "gloo", "log_lines": len(losses), "tail": proc.stdout.strip()[-300:]}


def step_profile(ctx: Context) -> dict[str, Any]:
    out = ctx.out / "profile"
    cmd = [sys.executable, "-m", "dgfusion", "profile", ctx.profile_config, "--device", ctx.device,
           "--data-root", str(ctx.data()), "--split", "all", "--repeats", "5" if ctx.cuda else "2",
           "--warmup", "2" if ctx.cuda else "1", "--out", str(out)]
    proc = _run(cmd, timeout=300 if ctx.cuda else 1800)  # paper-sized forwards take minutes on a CPU
    if proc.returncode != 0:
        raise RuntimeError(f"profile exited {proc.returncode}: {proc.stdout[-2000:]}")
    result = json.loads((out / "profile.json").read_text())
    ours = _paper_rows(result)
    table = ["| component | paper (RTX 3090, ms) | ours (ms) |", "|---|---|---|"]
    table += [f"| {k} | {PAPER_LATENCY_MS[k]} | {_fmt(ours.get(k))} |" for k in PAPER_LATENCY_MS]
    text = "\n".join(table)
    print(text)
    (out / "paper_table.md").write_text(text + "\n")
    return {"ours_ms": ours, "paper_ms": PAPER_LATENCY_MS,
            "ratio_dgfusion_over_bevfusion": _ratio(ours.get("DGFusion"), ours.get("BEVFusion")),
            "paper_ratio": round(PAPER_LATENCY_MS["DGFusion"] / PAPER_LATENCY_MS["BEVFusion"], 2)}


def _paper_rows(result: dict) -> dict[str, float | None]:
    """Our profile in the paper's four figures (whole forwards and the two instance modules)."""
    models = result.get("models", {})
    dg, base = models.get("dgfusion", {}), models.get("baseline", {})
    rows = dg.get("rows_ms", {})
    return {"BEVFusion": base.get("total_ms"), "DGFusion": dg.get("total_ms"),
            "IFG": rows.get("Instance Match Modules - IFG"), "DIPM": rows.get("Instance Match Modules - DIPM")}


# --------------------------------------------------------------------------- helpers


def _run(cmd: list[str], timeout: float) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.run(cmd, cwd=tempfile.gettempdir(), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=timeout)


def _max_diff(a, b) -> float:
    """Max abs difference relative to the largest magnitude (0 for two empty tensors)."""
    a, b = a.detach().double().cpu(), b.detach().double().cpu()
    if a.shape != b.shape:
        return math.inf
    if a.numel() == 0:
        return 0.0
    return float((a - b).abs().max() / a.abs().max().clamp_min(1e-12))


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ratio(a: float | None, b: float | None) -> float | None:
    return round(a / b, 2) if a and b else None


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}" if v >= 1 else f"{v:.2f}"


if __name__ == "__main__":
    sys.exit(main())
