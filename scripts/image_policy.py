"""A CNN policy from camera images behind the shield, beside the coordinate policy and the paper's
method, on paper_single (issue 31 item 4; docs/vision.md).

    python scripts/image_policy.py [--minutes 15] [--size 84] [--seeds 2] [--eval-seeds 5]
                                   [--out docs/vision]

For each training seed: trains SB3's PPO with ``CnnPolicy`` on ``--size`` x ``--size`` grey
images (``image.observation = "image"``, channel first) for ``--minutes`` of wall-clock time
(or ``--steps`` follower-steps), then PPO with ``MlpPolicy`` on the pixel coordinates (the
default observation) for the same number of steps. Both train on ``COPIES`` copies of
paper_single side by side behind the batched shield (``visform.train.vecenv.FormationVecEnv``:
each follower a slot, the images rendered in one batched call) with ``visform train``'s PPO
settings and reward normalisation. The shield reads the camera's coordinates
(``FormationCore.observe``), never the policy's input. Training senses with the exact
projection (``image.sensing = "projection"``: the 640 x 480 detector costs ~18 ms a step).
Each policy is then evaluated deterministically on ``--eval-seeds`` seeded episodes behind
``GymSafetyShield`` with both sensing modes (``detector``: OpenCV's ArUco on 640 x 480 images,
the observed image rendered beside it), as is the paper's method (``cbf``). Reported: RMS
formation error (m; mean and 95% interval over the training seeds), in-contract violations
(follower-steps inside the contract that ended with a leader with a row outside the image,
``visform.baselines.rollout.contract_violations``'s definition), the in-contract share,
follower-steps and training time. Writes ``image_policy.md``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnvWrapper

from visform.safety.qp import FEASIBLE_STATUSES
from visform.safety.shield import GymSafetyShield
from visform_env.gym_env import FormationGymEnv
from visform_env.io import atomic_write
from visform_env.tables import markdown_table

DETECTOR = {"observation": "image", "sensing": "detector", "width": 640, "height": 480,
            "obs_width": 84, "obs_height": 84}  # fmt: skip


#: the detector mode's [contract] pixel_std (px), docs/vision/detector_grid.md
PIXEL_STD = 0.5


def sections(image: dict | None) -> dict:
    """The scenario overrides of a sensing mode: the detector's contract covers its noise."""
    if not image:
        return {}
    out = {"image": image}
    if image.get("sensing") == "detector":
        out["contract"] = {"pixel_std": PIXEL_STD}
    return out


def make_env(image: dict | None):
    return GymSafetyShield(FormationGymEnv("paper_single", **sections(image)))


def evaluate(act, image: dict | None, seeds: list[int]) -> dict:
    """``act(obs) -> action`` on seeded episodes behind the shield."""
    sq, n_err, viol, inside, steps = 0.0, 0, 0, 0, 0
    for seed in seeds:
        env = make_env(image)
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(act(obs))
            done = term or trunc
            e = info["formation_error"]
            sq += float(np.sum(e**2))
            n_err += e.size
            ok = info["qp_status"] in FEASIBLE_STATUSES and not info["assumption_violated"]
            inside += ok
            viol += ok and bool(np.any(info["shield_rows"] & (info["barrier"] < 0)))
            steps += 1
    return {"rms": (sq / max(1, n_err)) ** 0.5, "violations": viol, "coverage": inside / steps,
            "steps": steps}  # fmt: skip


def cbf_row(seeds: list[int], sensing: str) -> dict:
    from visform.baselines.registry import resolve_policy
    from visform.baselines.rollout import contract_violations, episode_metrics, in_contract, rollout
    from visform_env.scenario import load_scenario

    cfg = load_scenario("paper_single", **sections({"sensing": sensing, "width": 640,
                                                    "height": 480}))  # fmt: skip
    factory, shielded, _ = resolve_policy("cbf")
    rec = rollout(cfg, factory, seeds, shield=shielded)
    rms = [episode_metrics(rec, b)["rms_formation_error"] ** 2 for b in range(len(seeds))]
    ic = [in_contract(rec, b) for b in range(len(seeds))]
    return {"rms": float(np.mean(rms)) ** 0.5,
            "violations": int(sum(contract_violations(rec, b).sum() for b in range(len(seeds)))),
            "coverage": float(np.mean(np.concatenate([x.ravel() for x in ic]))),
            "steps": int(rec.length.sum())}  # fmt: skip


class ImageSlots(VecEnvWrapper):
    """Makes ``FormationVecEnv``'s flat slot observations the follower's ``(C, H, W)`` uint8
    image again (``image.observation = "image"``), the space SB3's ``CnnPolicy`` reads; an ended
    slot's ``terminal_observation`` is already that image."""

    def __init__(self, venv, shape: tuple[int, int, int]):
        super().__init__(venv, observation_space=spaces.Box(0, 255, shape, dtype=np.uint8))
        self.shape = (venv.num_envs,) + tuple(shape)

    def reset(self) -> np.ndarray:
        return self.venv.reset().reshape(self.shape)

    def step_wait(self):
        obs, rew, done, infos = self.venv.step_wait()
        return obs.reshape(self.shape), rew, done, infos


#: PPO's settings for both learned policies: ``visform train``'s defaults (``TrainConfig``:
#: 16 copies, 128 steps a slot per rollout, minibatch 512, 10 epochs, Adam 3e-4, gamma 0.99)
COPIES, PPO_KW = 16, {"n_steps": 128, "batch_size": 512, "n_epochs": 10, "learning_rate": 3e-4,
                      "gamma": 0.99}  # fmt: skip


def train(image: dict | None, minutes: float | None, steps: int | None, seed: int):
    """PPO behind the batched shield on ``COPIES`` copies of paper_single (each follower a
    slot, ``visform.train.vecenv.FormationVecEnv``), ``CnnPolicy`` on the images when ``image``
    is given, else ``MlpPolicy`` on the coordinates; the reward normalised as ``visform
    train`` does (and the coordinates, not the images: the CNN scales them by 1/255). Stops at
    ``minutes`` of wall-clock time (mid-rollout: the steps of that last, partial rollout are
    counted but not learnt from) or at the end of the rollout that reaches ``steps``
    follower-steps.
    Returns ``(model, venv, seconds, steps)``; ``venv.normalize_obs`` maps an evaluation
    observation as training saw it."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    from visform.train.vecenv import FormationVecEnv
    from visform_env.scenario import load_scenario

    class Budget(BaseCallback):
        def _on_step(self) -> bool:
            return minutes is None or time.perf_counter() - start < 60 * minutes

    cfg = load_scenario("paper_single", **sections(image))
    venv = FormationVecEnv(cfg, COPIES, shield=True, seed=seed)
    if image:
        venv = ImageSlots(venv, venv.env.core.image_shape)
    venv = VecNormalize(venv, norm_obs=not image, norm_reward=True, gamma=PPO_KW["gamma"])
    model = PPO("CnnPolicy" if image else "MlpPolicy", venv, seed=seed, verbose=0, device="cpu",
                **PPO_KW)  # fmt: skip
    start = time.perf_counter()
    model.learn(total_timesteps=steps or 10**9, callback=Budget())
    venv.training = False
    return model, venv, time.perf_counter() - start, model.num_timesteps


def image_modes(size: int) -> tuple[dict, dict]:
    """The CNN's ``[image]`` overrides for training and projection-sensing evaluation, and for
    detector-sensing evaluation (640 x 480 for the detector, the observed ``size`` x ``size``
    image rendered beside it)."""
    obs = {"observation": "image", "width": size, "height": size}
    return obs, {**DETECTOR, "obs_width": size, "obs_height": size}


def summary(values: list[float], digits: str = ".3f") -> str:
    """``mean [low, high]`` over the training seeds (Student's t, 95%), or the one value."""
    from visform.train.stats import mean_ci

    m, lo, hi = mean_ci(values)
    return f"{m:{digits}}" if len(values) < 2 else f"{m:{digits}} [{lo:{digits}}, {hi:{digits}}]"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--minutes", type=float, default=15.0, help="the CNN's budget per seed")
    p.add_argument("--steps", type=int, default=None, help="or its budget in follower-steps")
    p.add_argument("--size", type=int, default=84, help="observed image side (px)")
    p.add_argument("--seeds", type=int, default=2, help="training seeds 0..N-1")
    p.add_argument("--eval-seeds", type=int, default=5)
    p.add_argument("--out", default="docs/vision")
    a = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)  # the machine is shared
    seeds = list(range(500, 500 + a.eval_seeds))
    obs_p, obs_d = image_modes(a.size)
    coords_d = {"sensing": "detector", "width": 640, "height": 480}
    runs: dict[tuple[str, str], list[dict]] = {}
    names = (f"PPO CnnPolicy ({a.size}x{a.size} images)", "PPO MlpPolicy (pixel coordinates)")
    for seed in range(a.seeds):
        cnn = train(obs_p, None if a.steps else a.minutes, a.steps, seed)
        mlp = train(None, None, cnn[3], seed)
        arms = ((names[0], cnn, (("projection", obs_p), ("detector", obs_d))),
                (names[1], mlp, (("projection", None), ("detector", coords_d))))  # fmt: skip
        for name, (model, venv, t, n), modes in arms:

            def act(obs, model=model, venv=venv):
                return model.predict(venv.normalize_obs(obs), deterministic=True)[0]

            for sensing, image in modes:
                row = {"train_s": t, "train_steps": n, "seed": seed, **evaluate(act, image, seeds)}
                runs.setdefault((name, sensing), []).append(row)
                print(name, sensing, row, flush=True)
    for sensing in ("projection", "detector"):
        row = {"train_s": 0.0, "train_steps": 0, **cbf_row(seeds, sensing)}
        runs[("cbf (the paper's method)", sensing)] = [row]
        print("cbf", sensing, row, flush=True)
    head = ["policy", "evaluated with sensing", "training seeds", "RMS formation error (m)",
            "violations (in contract)", "coverage", "eval follower-steps",
            "training follower-steps", "training time (s)"]  # fmt: skip
    body = []
    for (name, sensing), rows in runs.items():
        col = {k: [r[k] for r in rows] for k in rows[0]}
        body.append([name, sensing, str(len(rows)) if rows[0]["train_steps"] else "-",
                     summary(col["rms"]), str(sum(col["violations"])),
                     f"{100 * min(col['coverage']):.1f}%" if len(rows) == 1 else
                     f"{100 * min(col['coverage']):.1f}-{100 * max(col['coverage']):.1f}%",
                     str(sum(col["steps"])),
                     " / ".join(f"{n:,}" for n in col["train_steps"]) if rows[0]["train_steps"]
                     else "-",
                     " / ".join(f"{t:.0f}" for t in col["train_s"]) if rows[0]["train_steps"]
                     else "-"])  # fmt: skip
    budget = f"--steps {a.steps}" if a.steps else f"--minutes {a.minutes:g}"
    text = (f"# Policies from images behind the shield (paper_single)\n\nGenerated by `python "
            f"scripts/image_policy.py {budget} --size {a.size} --seeds {a.seeds} --eval-seeds "
            f"{a.eval_seeds}` (training seeds 0..{a.seeds - 1}, evaluation seeds {seeds[0]}.."
            f"{seeds[-1]}; one torch thread, training with exact-projection sensing). The RMS "
            "error is the mean over training seeds with its 95% Student-t interval; violations "
            "and eval follower-steps are summed over them; steps and times are per seed.\n\n"
            + "".join(line + "\n" for line in markdown_table(head, body)))  # fmt: skip
    path = Path(a.out)
    path.mkdir(parents=True, exist_ok=True)
    atomic_write(path / "image_policy.md", lambda fh: fh.write(text))
    print(text)


if __name__ == "__main__":
    main()
