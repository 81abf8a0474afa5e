"""``smcjax sweep SYSTEM --draws N [--spread NAME=FRACTION ...] [--out DIR] [--resume] ...``."""

from __future__ import annotations

import contextlib
import os
import sys
import time

from smcjax.cli.implementation_options import implementation_from_args
from smcjax.cli.options import check_output_dir, parse_key_values, parse_spread, resolve_run_settings
from smcjax.errors import ConfigError
from smcjax.plots.sweep import save_sweep_figures
from smcjax.studies.sweep import print_summary, run_sweep, use_cpu_devices
from smcjax.studies.sweep.config import check_shard
from smcjax.studies.sweep.distributed import check_scheduler, check_workers, dask_client, import_distributed
from smcjax.studies.sweep.store import chunk_ranges
from smcjax.systems.actuator_limits import CONTINUOUS, implementation_for


def check_engine_options(args) -> None:
    """Refuse combinations of --shard / --scheduler / --dask-workers / --plot / --tol before any compute."""
    shard = check_shard(args.shard)
    dask = args.scheduler is not None or args.dask_workers is not None
    if args.scheduler is not None and args.dask_workers is not None:
        raise ConfigError("give either --scheduler ADDRESS or --dask-workers N, not both")
    if shard is not None and dask:
        raise ConfigError("give either --shard K/N or a Dask cluster (--scheduler / --dask-workers), not both")
    if shard is not None and (args.plot or args.tol):
        raise ConfigError("a --shard writes chunk files only: give --plot / --tol to 'smcjax merge DIR'")
    if args.dask_workers is not None:
        check_workers(args.dask_workers)
    if dask:
        import_distributed()
    if args.scheduler is not None:
        check_scheduler(args.scheduler)


def check_trajectories(args, implementation) -> int:
    """``--trajectories N``: 0 <= N <= --draws (refused, never clipped); default 64 with --plot (at most
    --draws), else 0."""
    if args.trajectories is None:
        return min(64, max(args.draws, 0)) if args.plot and implementation is None else 0
    if not 0 <= args.trajectories <= args.draws:
        raise ConfigError(f"--trajectories must be an integer in [0, --draws {args.draws}] (the first N draws' "
                          f"e(t), u(t)), got {args.trajectories}")
    return args.trajectories


def print_shard(r, out: str) -> None:
    info = r.metadata["shard"]
    t = r.metadata["timing"]
    print(f"shard {info['index']}/{info['count']} of {out}: chunk(s) {chunk_ranges(info['chunks']) or 'none'} "
          f"({t['chunks_computed']} computed, {r.metadata['resume']['chunks_reused']} reused, "
          f"compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s)"
          + ("" if info["complete"] else "; this shard is not finished"))
    print(f"a shard writes no results.npz / summary.json: when every shard has finished, run "
          f"'smcjax merge {out}'")


def sweep_command(args) -> int:
    """``smcjax sweep``: run (or resume) a sweep, print its summary, optionally draw figures."""
    if "XLA_FLAGS" not in os.environ or "device_count" not in os.environ["XLA_FLAGS"]:
        use_cpu_devices(args.cpu_devices)
    implementation = implementation_from_args(args)  # --sample-period ...: the sampled-data engine
    s = resolve_run_settings(args)  # the same controller / gains / step rules as smcjax run
    ex, name = s["example"], s["controller_name"]
    spread = parse_spread(args.spread) or None
    tol = parse_key_values(args.tol, "--tol")
    fixed = parse_key_values(args.actual, "--actual")
    out = args.out or f"sweep-{ex.name}-{name}"
    check_output_dir(out, "--out")
    implementation = implementation_for(ex, implementation)  # + the model's actuator limits
    requested = CONTINUOUS if implementation is None else implementation  # --continuous stays off downstream
    n_traj = check_trajectories(args, implementation)
    check_engine_options(args)
    args.resolved_out = out  # for the one-line message after Ctrl-C or a full disk (smcjax.cli.main)
    dask = args.scheduler is not None or args.dask_workers is not None
    t0 = time.perf_counter()
    with dask_client(args.scheduler, args.dask_workers) if dask else contextlib.nullcontext() as client:
        r = run_sweep(
            ex, name, s["gains"], draws=args.draws, spread=spread, dist=args.dist, seed=args.seed,
            fixed=fixed, chunk=args.chunk, settings=s["settings"], method=args.method,
            trajectories=n_traj, traj_points=args.traj_points, tolerances=tol, out=out,
            resume=args.resume, progress=not args.no_progress, shard=args.shard, client=client,
            implementation=requested, backend=args.backend,
        )
    wall = time.perf_counter() - t0
    if args.shard is not None:
        print_shard(r, out)
        return 0
    print_summary(r.summary, wall)
    if args.plot:
        for path in save_sweep_figures(r, os.path.join(out, "figures")):
            print(f"wrote {path}")
    print(f"wrote {out}/results.npz, metadata.json, summary.json")
    return every_draw_diverged(r.summary)


def every_draw_diverged(summary) -> int:
    """Exit status 1 (with a line on stderr) when every draw of the sweep diverged, else 0 (as run and
    worst-case: a result that is no result fails)."""
    draws, diverged = int(summary.get("draws", 0)), int(summary.get("diverged_draws", 0))
    if draws and diverged == draws:
        print(f"every one of the {draws} draws diverged: the sweep has no valid result (exit status 1)",
              file=sys.stderr)
        return 1
    return 0
