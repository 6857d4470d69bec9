"""What each method keeps after training to act on every task it was trained on: the numbers, their bytes
(float32), how that grows with the task count N, and up to which N it is exact.

Plain arithmetic on a study's recorded config (no jax), so the report and users' own tools can ask it.

- A stored network per task (``ppo-stored``): N actors, exact for any N.
- HN-PPO: the hypernetwork (embedding -> hidden layers -> one linear head emitting every target number)
  and one embedding per task: constant but for the embeddings. Under the output rule its head holds each
  earlier task exactly while the tasks' augmented last-hidden features (``[h, 1]``) stay linearly
  independent: at most ``hidden[-1] + 1`` tasks. Under the paper's rule the penalty is soft: no task
  count is exact. While it trains a task, either rule also holds the regularizer's targets, one
  generated network per earlier task.
- One network through the sequence (``ppo-finetune``; ``ppo`` and ``hnppo-fresh`` read with the current
  agent): constant, and exact only for the task it trained last.
"""

from __future__ import annotations


def mlp_numbers(sizes) -> int:
    """Weights and biases of a dense MLP with layer widths ``sizes`` (input first)."""
    return sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:]))


def target_numbers(network: dict) -> tuple[int, int]:
    """``(actor, critic)`` numbers of the target networks (the actor's log-std included)."""
    obs, act, hidden = network["obs_dim"], network["action_dim"], list(network["hidden"])
    return mlp_numbers([obs, *hidden, act]) + act, mlp_numbers([obs, *hidden, 1])


def kept_after_training(config: dict, n_tasks: int) -> dict:
    """For a recorded TrainConfig dict (study.json's ``config``) and ``n_tasks``: ``numbers`` and ``bytes``
    kept to act on every task, ``per_task`` (what one more task adds), ``exact_up_to`` (the largest N held
    exactly; None: any N), ``what`` (one line) and ``compression_ratio`` (``numbers`` over the N target
    networks' numbers: below 1 it is smaller than a list of them)."""
    method = config["method"]
    hn = config.get("hnppo") or {}
    network = (hn.get("network") if method.startswith("hnppo") else (config.get("ppo") or {}).get("network")) or \
        {"obs_dim": 15, "action_dim": 6, "hidden": [64, 64]}
    actor, critic = target_numbers(network)
    if method in ("hnppo", "hnppo-fc", "hnppo-fresh"):
        n_out = actor + (critic if method != "hnppo-fc" else 0)
        hidden = list(hn.get("hypernet_hidden", [640, 640]))
        emb = int(hn.get("embedding_dim", 8))
        chunk = int(hn.get("chunk_size", 0) or 0)
        if chunk:  # a chunked hypernetwork: chunk embeddings and one body emitting a chunk
            d_c, n_chunks = int(hn.get("chunk_embedding_dim", 8)), -(-n_out // chunk)
            theta = n_chunks * d_c + mlp_numbers([emb + d_c, *hidden, chunk])
            theta += n_out if hn.get("base_vector") else 0  # one base number per generated number
        else:
            theta = mlp_numbers([emb, *hidden, n_out])
        if method == "hnppo-fresh":  # scored with the current agent: one hypernetwork, one task exact
            numbers, per_task, exact, what = theta + emb, 0, 1, "the last task's hypernetwork"
        else:
            output_rule = hn.get("update_rule", "paper") == "output"
            per_task = emb
            heads = ""
            if hn.get("task_heads"):  # a stored actor mean layer per task beside its embedding
                head = network["action_dim"] * (list(network["hidden"])[-1] + 1)
                per_task += head
                heads = f" and mean layers of {head:,}"
            numbers = theta + per_task * n_tasks
            exact = hidden[-1] + 1 if output_rule else 0
            what = (f"hypernetwork ({theta:,}) + {n_tasks} embeddings of {emb}{heads}; while training, the "
                    f"regularizer's targets too ({n_out:,} per earlier task)")
    elif method == "ppo-stored":
        numbers, per_task, exact, what = actor * n_tasks, actor, None, f"{n_tasks} stored actors of {actor:,}"
    else:  # ppo, ppo-finetune: the current agent acts on every task
        numbers, per_task, exact, what = actor, 0, 1, "the current actor"
    generated = {"hnppo": actor + critic, "hnppo-fc": actor, "hnppo-fresh": actor + critic}.get(method, actor)
    return {"numbers": numbers, "bytes": 4 * numbers, "per_task": per_task, "exact_up_to": exact, "what": what,
            # what is kept over the task networks it stands for (< 1: smaller than a stored list)
            "compression_ratio": numbers / (generated * n_tasks)}


def human_bytes(n: int) -> str:
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("KB", 1e3)):
        if n >= size:
            return f"{n / size:.{1 if n < 10 * size else 0}f} {unit}"
    return f"{n} B"


def exact_text(exact) -> str:
    return "any N" if exact is None else ("not exact (soft penalty)" if exact == 0 else
                                          ("the last task only" if exact == 1 else f"N <= {exact:,}"))


def growth_text(per_task: int) -> str:
    return "constant" if per_task == 0 else f"+{per_task:,} per task"

