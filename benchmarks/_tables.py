"""Shared by the benchmarks: the per-stage timing table of one executor run."""

from __future__ import annotations


def print_stages(manifest: dict, frames: int, *, width: int = 10,
                 skip_cached: bool = False) -> None:
    """Print stage, status, seconds and ms per frame for each stage of a run's manifest
    (executor.run(...).manifest), in run order; skip_cached leaves out stages not computed."""
    st = manifest["stages"]
    print(f"{'stage':<{width}} {'status':<8} {'s':>7} {'ms/frame':>9}")
    for name in manifest["order"]:
        r = st[name]
        if skip_cached and r["status"] == "cached":
            continue
        print(f"{name:<{width}} {r['status']:<8} {r['seconds']:7.2f} "
              f"{1000 * r['seconds'] / frames:9.1f}")
