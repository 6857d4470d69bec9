"""Seeds sharded over devices: training speed of one study with its seeds on 1 device against D devices.

    python -m experiments.bench.scaling [--method ppo] [--preset cpu] [--seeds 1,2,3,4] [--devices 1,2]
                                        [--chunks 3] [--out report.json]

For each device count a fresh Python process (XLA reads ``--xla_force_host_platform_device_count`` only at
start, so on CPU every child sees as many devices as the largest count) runs ``run_study`` on task 0 with
``--chunks`` evaluation periods and ``hnppo_jax.layout.SeedLayout(D)``. It reports, per layout, the
median policy steps/s over the chunks after the first (the first one compiles), the whole wall time, and
each seed's final evaluation; then ``speedup`` = steps/s(D) / steps/s(first layout), and
``numbers_agree``: whether those evaluations agree within rel 1e-5 across layouts. A layout changes how
many seeds each program vmaps, and so the float32 rounding; over many updates that can grow into other
trajectories (docs/SCALING.md), as changing the seed list does.

On a CPU the forced devices are partitions of the same cores: what this measures there is the cost of
sharding, not a gain. On a machine with several accelerators the same command measures the gain.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _parse_counts(text: str) -> tuple[int, ...]:
    try:
        counts = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--devices must be comma-separated ints, got {text!r}") from None
    if not counts or any(c < 1 for c in counts):
        raise argparse.ArgumentTypeError(f"--devices must be positive ints, got {text!r}")
    return counts


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.bench.scaling", description=__doc__.splitlines()[0])
    p.add_argument("--method", default="ppo", choices=("ppo", "ppo-finetune", "hnppo-fresh", "hnppo", "hnppo-fc"))
    p.add_argument("--preset", default="cpu")
    p.add_argument("--seeds", default="1,2,3,4")
    p.add_argument("--devices", type=_parse_counts, default=(1, 2), help="device counts to compare, e.g. 1,2")
    p.add_argument("--chunks", type=int, default=3, help="evaluation periods per layout (>= 2: the first compiles)")
    p.add_argument("--out", type=Path, default=None, help="write the report here (JSON)")
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)  # one layout, in this process
    return p


def _run_child(args) -> dict:
    from experiments import run_cl

    parser = run_cl.build_parser()
    run_args = parser.parse_args(["--method", args.method, "--tasks", "0", "--seeds", args.seeds,
                                  "--preset", args.preset, "--out", "unused"])
    config = run_cl.build_config(run_args, parser)
    import dataclasses

    import jax

    config = dataclasses.replace(config, updates_per_task=(config.eval_every * args.chunks,) * 6)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from hnppo_jax.layout import SeedLayout
    from hnppo_jax.study import run_study

    rates = []
    t0 = time.time()
    results = run_study(config, (0,), run_args.seeds, None, layout=SeedLayout(args.child),
                        on_progress=lambda e: rates.append(e["steps_per_s"]) if e["kind"] == "chunk" else None)
    return {"devices": args.child, "visible_devices": jax.device_count(), "wall_s": time.time() - t0,
            "chunk_steps_per_s": rates, "steps_per_s": statistics.median(rates[1:]),
            "final_success": [c[-1] for c in results["curves"][0]["success"]],
            "final_distance": [c[-1] for c in results["curves"][0]["distance"]]}


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.chunks < 2:
        parser.error(f"--chunks must be >= 2 (the first chunk compiles), got {args.chunks}")
    n_seeds = len(args.seeds.split(","))
    bad = [d for d in args.devices if n_seeds % d]
    if bad:
        parser.error(f"{n_seeds} seeds do not split evenly over {bad} devices")
    if args.out is not None and args.out.is_dir():
        parser.error(f"--out {args.out} is a directory")
    if args.child is not None:
        out = _run_child(args)
        print("RESULT " + json.dumps(out), flush=True)
        return out
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={max(args.devices)}"}
    layouts = []
    for d in args.devices:
        cmd = [sys.executable, "-m", "experiments.bench.scaling", "--method", args.method, "--preset", args.preset,
               "--seeds", args.seeds, "--chunks", str(args.chunks), "--child", str(d)]
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
        if proc.returncode:
            sys.exit(f"the {d}-device run failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}")
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1]
        layouts.append(json.loads(line[len("RESULT "):]))
        r = layouts[-1]
        print(f"{d} device(s): {r['steps_per_s']:.0f} policy steps/s (median of chunks 2..{args.chunks}), "
              f"wall {r['wall_s']:.0f} s", flush=True)
    base = layouts[0]
    same = all(abs(a - b) <= 1e-5 * max(1.0, abs(a)) for r in layouts[1:]
               for a, b in zip(base["final_distance"] + base["final_success"], r["final_distance"] + r["final_success"]))
    report = {"method": args.method, "preset": args.preset, "seeds": args.seeds, "chunks": args.chunks,
              "cpu_count": os.cpu_count(), "layouts": layouts,
              "speedup": {str(r["devices"]): r["steps_per_s"] / base["steps_per_s"] for r in layouts},
              "numbers_agree": same}
    print(json.dumps({k: report[k] for k in ("speedup", "numbers_agree")}))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
