"""How many kernels does the paper rule's minibatch step run, beside its variants and PPO's step?

    python -m experiments.probes.step_kernels --preset compact-base --method hnppo-fc --own-log-std --task-heads
        [--task 5]

Compiles, without running, the four steps that ``experiments.bench.train``'s step phase times: the agent's
paper-rule step at task ``--task`` (every earlier slot held), the same step without the lookahead (the
regularizer's gradient taken at theta) and without the regularizer (beta = 0), and PPO's own step on the same
minibatch shape. Prints, per step, the compiled program's top-level instructions by kind (XLA:CPU runs each
fusion, dot and copy as one kernel). Why: on CPU a step this small is bound by how many kernels it runs and
in what order more than by its arithmetic (docs/BENCHMARKS.md, the compact step), so the count is the lever
that target 3's timing cannot show on its own. Flags are the benchmark's (``experiments.bench.train``).
"""

from __future__ import annotations

import collections
import json
import re

KINDS = ("fusion", "dot", "copy", "custom-call")


def instruction_kinds(hlo_text: str) -> collections.Counter:
    """The ENTRY computation's instructions of a compiled module's text, counted by opcode (parameters,
    constants and tuple plumbing included; sub-computations, which fusions call, not)."""
    m = re.search(r"^ENTRY [^\n]*\{\n(.*?)\n\}", hlo_text, re.S | re.M)
    if m is None:
        raise ValueError("no ENTRY computation in the module's text")
    kinds = collections.Counter()
    for line in m.group(1).split("\n"):
        op = re.search(r"=\s+\S+\s+([a-z][\w\-]*)\(", line)
        if op:
            kinds[op.group(1)] += 1
    return kinds


def count_steps(config, peer_config, task: int = 5) -> dict:
    """``{step name: Counter of instruction kinds}`` for the paper step, its two variants and PPO's."""
    import jax

    from experiments.bench.train import _synthetic_minibatch, held_state, paper_step_variants
    from hnppo_jax import train

    batch = _synthetic_minibatch(config, jax.random.PRNGKey(0))
    state = held_state(config, task)
    steps = {"paper": config, **paper_step_variants(config)}
    out = {}
    for name, c in steps.items():
        agent = train.make_agent(c)
        working = jax.jit(agent.open)(state)
        out[name] = instruction_kinds(jax.jit(agent.update).lower(working, batch).compile().as_text())
    ppo = train.make_agent(peer_config)
    ppo_state = ppo.open(jax.jit(ppo.init)(jax.random.PRNGKey(0)))
    out["ppo"] = instruction_kinds(jax.jit(ppo.update).lower(ppo_state, batch).compile().as_text())
    return out


def main(argv=None) -> dict:
    from experiments.bench import train as bench

    parser = bench.build_parser()
    parser.prog = "python -m experiments.probes.step_kernels"
    parser.add_argument("--task", type=int, default=5,
                        help="the task position whose step is counted, every earlier one held (default 5)")
    args, config, peer_config = bench.parse(argv, parser)
    if not config.is_hn or config.hnppo.update_rule != "paper" or config.hnppo.beta <= 0:
        parser.error("step_kernels counts the paper rule's step with its regularizer: pick an HN method "
                     "whose update rule is paper (e.g. --preset compact-base) and beta > 0")
    task = args.task
    if not 0 <= task < config.hnppo.max_tasks:
        parser.error(f"--task must be in [0, {config.hnppo.max_tasks - 1}], got {task}")
    counts = count_steps(config, peer_config, task)
    print(f"{'step':16s} {'instructions':>12s} " + " ".join(f"{k:>11s}" for k in KINDS))
    for name, c in counts.items():
        print(f"{name:16s} {sum(c.values()):12d} " + " ".join(f"{c.get(k, 0):11d}" for k in KINDS))
    res = {name: dict(c) for name, c in counts.items()}
    print(json.dumps({"preset": args.preset, "method": args.method, "task": task, "kinds": res}), flush=True)
    return res


if __name__ == "__main__":
    main()
