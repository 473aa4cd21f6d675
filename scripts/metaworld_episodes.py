"""Renders Meta-World v3 scripted-expert episodes into the per-episode .npz layout.

Real-physics robot video that a fresh machine can make for itself (the PyPI `metaworld` and
`mujoco` packages, MuJoCo's EGL backend on Mesa's software renderer; no GPU, no download at
run time): each task's scripted policy, Gaussian action noise, each action held for
`--repeat` simulator steps per frame, the fixed `corner4` camera turned upright. Writes
`<out>/metaworld_<task>_v3/{train,test}_eps_XXXXXXXX.npz` (test iff index % 10 == 0) with
keys `image` uint8 [T,H,W,3], `action` float32 [T,4] (applied after image[t]), `reward`
float32 [T] (its answer, summed over the held steps) and `success` bool [T]: the layout of
../shared/data/metaworld-expert. Existing episodes are kept, so a second run only fills gaps;
each file appears by rename, so an interrupted run leaves no torn episode.

usage: MUJOCO_GL=egl python3 scripts/metaworld_episodes.py --out DIR [--tasks reach push]
       [--episodes 40] [--frames 32] [--size 64] [--repeat 4] [--noise 0.1] [--seed 7] [--jobs 1]
       [--supersample 1]
"""

import argparse
import concurrent.futures
import multiprocessing
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402


def frame(env, supersample):
    """The camera's image, upright; a supersampled render averaged down in `supersample`² blocks."""
    # The raw corner4 frame is rotated by 180 degrees.
    image = env.render()[::-1, ::-1]
    if supersample == 1:
        return image.copy()
    h, w, c = image.shape
    blocks = image.reshape(h // supersample, supersample, w // supersample, supersample, c)
    return np.rint(blocks.mean(axis=(1, 3), dtype=np.float32)).astype(np.uint8)


def episode(env, policy, rng, frames, repeat, noise, supersample):
    """One episode: `frames` rendered frames, the noisy expert action after each."""
    obs, _ = env.reset()
    images, actions, rewards, success = [], [], [], []
    for _ in range(frames):
        images.append(frame(env, supersample))
        a = np.clip(policy.get_action(obs) + rng.normal(0.0, noise, 4), -1.0, 1.0).astype(np.float32)
        reward, solved = 0.0, False
        for _ in range(repeat):
            obs, r, _, _, info = env.step(a)
            reward += float(r)
            solved = solved or bool(info["success"])
        actions.append(a)
        rewards.append(reward)
        success.append(solved)
    return {
        "image": np.stack(images).astype(np.uint8),
        "action": np.stack(actions),
        "reward": np.asarray(rewards, np.float32),
        "success": np.asarray(success, bool),
    }


def render_task(task, args):
    import metaworld
    from metaworld.policies import ENV_POLICY_MAP

    name = f"metaworld_{task.replace('-', '_')}_v3"
    folder = Path(args.out) / name
    folder.mkdir(parents=True, exist_ok=True)
    paths = [folder / f"{'test' if i % 10 == 0 else 'train'}_eps_{i:08d}.npz" for i in range(args.episodes)]
    todo = [i for i, p in enumerate(paths) if not p.exists()]
    if not todo:
        return
    env_name = f"{task}-v3"
    mt1 = metaworld.MT1(env_name, seed=args.seed)
    px = args.size * args.supersample
    env = mt1.train_classes[env_name](render_mode="rgb_array", camera_name="corner4", width=px, height=px)
    if args.supersample == 1:
        # A smaller shadow map than MuJoCo's 4096² halves the software renderer's time per frame.
        env.model.vis.quality.shadowsize = 1024
    else:
        # Supersampling is the anti-aliasing: without MuJoCo's 4× multisampling and with a
        # 256² shadow map, a 64 px frame averaged to 32 px renders in a third of the time
        # of a multisampled 32 px one on Mesa's software renderer.
        env.model.vis.quality.offsamples = 0
        env.model.vis.quality.shadowsize = 256
    policy = ENV_POLICY_MAP[env_name]()
    started = time.time()
    for i in todo:
        # Each episode its own noise stream and task (object and goal positions), so a gap
        # filled later is the episode an uninterrupted run would have written.
        env.set_task(mt1.train_tasks[i % len(mt1.train_tasks)])
        rng = np.random.default_rng([args.seed, i])
        ep = episode(env, policy, rng, args.frames, args.repeat, args.noise, args.supersample)
        # A name the episode listing never picks up (it takes *_eps_*.npz).
        tmp = paths[i].parent / f".{paths[i].name}.tmp"
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **ep)
        tmp.rename(paths[i])
        done = todo.index(i) + 1
        print(f"{name}: {done}/{len(todo)} episodes rendered, {time.time() - started:.0f} s", file=sys.stderr, flush=True)
    env.close()


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--tasks", nargs="+", default=["reach", "push", "door-open", "window-open", "faucet-open", "plate-slide"])
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--frames", type=int, default=32)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--repeat", type=int, default=4, help="simulator steps per frame")
    p.add_argument("--noise", type=float, default=0.1, help="std of the Gaussian action noise")
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--jobs", type=int, default=1, help="tasks rendered at once, one process each")
    p.add_argument("--supersample", type=int, default=1, help="render N× larger without multisampling, average down")
    args = p.parse_args()
    if args.episodes < 1 or args.frames < 2 or args.size < 8 or args.repeat < 1 or args.noise < 0 or args.jobs < 1 or args.supersample < 1:
        p.error("--episodes >= 1, --frames >= 2, --size >= 8, --repeat >= 1, --noise >= 0, --jobs >= 1 and --supersample >= 1")
    if args.jobs == 1:
        for task in args.tasks:
            render_task(task, args)
        return
    # Spawned, not forked: each process opens its own EGL context. A task's episodes depend
    # only on (seed, index), so the split over processes changes no frame.
    spawn = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(args.jobs, mp_context=spawn) as pool:
        for done in [pool.submit(render_task, task, args) for task in args.tasks]:
            done.result()


if __name__ == "__main__":
    main()
