"""Watch a trained policy open a door: one episode rendered offscreen to a GIF or an MP4.

    python -m experiments.render RUN_DIR --task T [--world I] [--seed S] [--after-task K] [--steps N]
                                 [--width W] [--height H] [--fps F] --out door.gif|door.mp4

Loads the study's checkpoint (default: the last finished task) and plays the policy that the study scores
task ``T`` with (the Gaussian mean), on evaluation world ``I`` (``worlds.eval_world_index(I)``, the same
world and reset noise as the study's evaluation of that world) for the seed ``S`` (default: the study's
first). The episode runs in the env (either physics backend); its ``qpos`` trajectory is then drawn with
MuJoCo's own renderer from a fixed camera that looks at hook, handle and door, each frame captioned with
the time, the door angle, the lever angle and success. The format follows the file name: ``.gif`` through
Pillow, ``.mp4`` through imageio's ffmpeg plugin.

OpenGL: ``MUJOCO_GL`` is read once, when ``mujoco`` is imported, so this command sets it before that
import: ``egl`` where libEGL is found, else ``osmesa``; a value the user set wins.
"""

from __future__ import annotations

import argparse
import ctypes.util
import os
import sys
from pathlib import Path

from door_mjx.rendering import choose_gl, render_frames  # noqa: F401 (this command's, and the tests')
from experiments.cli_types import int_at_least

FORMATS = (".gif", ".mp4")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.render", description=__doc__.splitlines()[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--task", type=int_at_least("--task", 0), required=True, help="task id to play")
    p.add_argument("--world", type=int_at_least("--world", 0), default=0, help="evaluation world index")
    p.add_argument("--seed", type=int, default=None, help="which of the study's seeds (default: its first)")
    p.add_argument("--after-task", type=int_at_least("--after-task", 0), default=None,
                   help="task position K of the checkpoint (default: the last finished)")
    p.add_argument("--steps", type=int_at_least("--steps", 1), default=None,
                   help="policy steps to play (default: the episode length)")
    p.add_argument("--width", type=int_at_least("--width", 16), default=480, help="frame width in pixels (default 480)")
    p.add_argument("--height", type=int_at_least("--height", 16), default=360, help="frame height in pixels (default 360)")
    p.add_argument("--fps", type=int_at_least("--fps", 1), default=None,
                   help="frames per second (default: real time, one frame per policy step)")
    p.add_argument("--out", type=Path, required=True, help="door.gif or door.mp4")
    return p


def play_episode(env, actor, task: int, world: int, steps: int, eval_seed: int = 0) -> dict:
    """One deterministic episode on evaluation world ``world``: numpy ``qpos [steps + 1, nq]``, ``door_angle``,
    ``lever_angle``, ``success`` ``[steps + 1]`` and the world's parameters."""
    import jax
    import jax.numpy as jnp

    from door_mjx.worlds import eval_world_index
    from hnppo_jax.evaluate import gaussian_mean_policy

    def run(actor):
        # The key the evaluation gives this world, so the episode is the one the study scored. A batch of
        # one, as the evaluation steps its worlds (the MuJoCo C backend is called on batches).
        key = jax.random.fold_in(jax.random.PRNGKey(eval_seed), world)
        state = jax.vmap(env.reset, in_axes=(0, None, 0))(key[None], task, eval_world_index(jnp.arange(world, world + 1)))

        def step(s, _):
            s = jax.vmap(env.step)(s, gaussian_mean_policy(actor, s.obs))
            return s, (s.data.qpos[0], s.metrics["door_angle"][0], s.metrics["lever_angle"][0], s.success[0])

        _, (q, door, lever, ok) = jax.lax.scan(step, state, None, length=steps)
        first = (state.data.qpos, jnp.zeros((1,)), jnp.zeros((1,)), jnp.zeros((1,)))
        q, door, lever, ok = (jnp.concatenate([a, b]) for a, b in zip(first, (q, door, lever, ok)))
        return q, door, lever, ok, jax.tree.map(lambda x: x[0], state.world)

    q, door, lever, ok, w = jax.device_get(jax.jit(run)(actor))
    return {"qpos": q, "door_angle": door, "lever_angle": lever, "success": ok, "world": w}


def write_video(path: Path, frames, fps: int) -> None:
    """Write ``frames`` to ``path`` (.gif with Pillow, .mp4 with imageio-ffmpeg), atomically."""
    tmp = path.with_name(path.name + ".tmp" + path.suffix)
    if path.suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(f) for f in frames]
        images[0].save(tmp, save_all=True, append_images=images[1:], duration=max(1, round(1000 / fps)), loop=0)
    else:
        import imageio.v2 as imageio

        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", macro_block_size=1) as w:
            for f in frames:
                w.append_data(f)
    os.replace(tmp, path)


def main(argv=None) -> dict:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.out.suffix.lower() not in FORMATS:
        parser.error(f"--out {args.out}: the file name must end in {' or '.join(FORMATS)}")
    if args.out.is_dir():
        parser.error(f"--out {args.out} is a directory; give a file name")
    gl = choose_gl()  # before anything imports mujoco
    from door_mjx.tasks import TASKS
    from experiments import evaluate

    study, config, ck, k = evaluate.load_study(args.run_dir, args.after_task, parser)
    trained = study["tasks"][: k + 1]
    if args.task not in trained:
        parser.error(f"--task {args.task} not trained by task position {k} (trained: {trained})")
    seeds = study["seeds"]
    seed = seeds[0] if args.seed is None else args.seed
    if seed not in seeds:
        parser.error(f"--seed {seed} is not one of the study's seeds {seeds}")
    if args.world >= config.env.worlds_per_task:
        parser.error(f"--world must be < {config.env.worlds_per_task} (the world pool)")
    steps = args.steps or config.env.episode_length
    fps = args.fps or max(1, round(1.0 / config.env.physics.policy_dt))

    import jax

    from hnppo_jax import study as study_lib

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    progs, agents, actors, _ = evaluate.load_agents(config, study, ck, parser)
    actor = jax.tree.map(lambda x: x[seeds.index(seed)],
                         evaluate.study_actor(config, study, progs, agents, actors, k, args.task))
    ep = play_episode(study_lib.get_env(config.env), actor, args.task, args.world, steps, config.eval_seed)
    dt = config.env.physics.policy_dt
    captions = [f"{TASKS[args.task].name}  t {t * dt:4.1f} s  door {abs(ep['door_angle'][t]):.2f} rad  "
                f"lever {abs(ep['lever_angle'][t]):.2f} rad  {'OPEN' if ep['success'][t] else ''}"
                for t in range(steps + 1)]
    try:
        frames = render_frames(config.env.physics, ep["world"], ep["qpos"], args.width, args.height, captions)
    except Exception as exc:  # no usable OpenGL: say which backend was tried
        parser.error(f"could not render with MUJOCO_GL={gl} ({type(exc).__name__}: {exc}); "
                     "install Mesa's EGL or OSMesa, or set MUJOCO_GL yourself")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_video(args.out, frames, fps)
    info = {"out": str(args.out), "task": args.task, "world": args.world, "seed": seed, "after_task": k,
            "frames": int(len(frames)), "fps": fps, "success": bool(ep["success"][-1]),
            "max_door_angle": float(abs(ep["door_angle"]).max()), "mujoco_gl": gl}
    print(info)
    return info


if __name__ == "__main__":
    main(sys.argv[1:])
