"""Why the detector misses a leader in closed loop: what the image shows where eq. (6) puts it.

    python scripts/detector_misses.py [--scenario v5] [--seconds 20] [--every 10]

One seeded episode (seed 100) of ``--scenario`` with the paper's method behind the shield and
``image.sensing = "detector"`` (640 x 480; 0.4 m markers on v5, as scripts/detector_shield.py).
For every ``--every``-th step with a missed frame, each leader that the pixel model has in view
and unoccluded but that the detector missed is classified by the first thing the ray through
its projected feature point meets (``ImageCamera.render(..., labels=True)``): another robot's
marker, another robot's body, or the leader's own marker. In the last case the marker is either
cut by the image border or visible but not decoded. Prints the counts and the misses per
follower and slot.
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from visform.baselines.registry import resolve_policy
from visform.baselines.rollout import rollout
from visform_env.camera import project, relative_body
from visform_env.camera_image import LABEL_MARKER, ImageCamera
from visform_env.core import FormationCore
from visform_env.scenario import load_scenario

MARKER = {"v5": 0.4}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scenario", default="v5")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--every", type=int, default=10)
    a = p.parse_args(argv)
    image = {"sensing": "detector", "width": 640, "height": 480}
    if a.scenario in MARKER:
        image["marker_size"] = MARKER[a.scenario]
    cfg = load_scenario(a.scenario, image=image, contract={"pixel_std": 0.5},
                        episode={"duration": a.seconds})  # fmt: skip
    factory, shielded, _ = resolve_policy("cbf")
    rec = rollout(cfg, factory, [100], shield=shielded)
    core = FormationCore(cfg)
    cam = ImageCamera(cfg, core.names, core.followers, core.leader)
    W, H = cfg.image.width, cfg.image.height
    n = int(rec.length[0])
    want = rec.visible[1 : n + 1, 0] & ~rec.occluded[1 : n + 1, 0] & core.slot_mask
    miss = want & ~rec.seen[1 : n + 1, 0]
    counts: collections.Counter = collections.Counter()
    for t in np.unique(np.nonzero(miss)[0])[:: a.every]:
        poses = rec.poses[t + 1, 0][None]
        _, labels = cam.render(poses, labels=True)
        # eq. (3) then eq. (6): each follower's leaders in its pixels
        rel = relative_body(poses[:, core.followers][:, :, None, :],
                            poses[:, core.slot_leaders, :2])  # fmt: skip
        pixel = project(rel, cfg.camera.intrinsics())[0][0]
        for f, s in zip(*np.nonzero(miss[t]), strict=True):
            j = core.slot_leaders[f, s]
            u, v = cam.to_image(pixel[f, s])
            lab = labels[0, f, min(int(v), H - 1), min(int(u), W - 1)]
            if lab >= LABEL_MARKER and lab != LABEL_MARKER + j:
                counts["another robot's marker in front"] += 1
            elif 0 <= lab < LABEL_MARKER and lab != j:
                counts["another robot's body in front"] += 1
            elif lab == LABEL_MARKER + j:
                ys, xs = np.nonzero(labels[0, f] == LABEL_MARKER + j)
                cut = xs.min() == 0 or xs.max() == W - 1 or ys.min() == 0 or ys.max() == H - 1
                counts["cut by the border" if cut else "visible, not decoded"] += 1
            else:
                counts["other"] += 1
    print(f"{a.scenario}: {n} steps, {int(miss.sum())} missed of {int(want.sum())} wanted "
          f"leader-frames; every {a.every}th step with a miss classified: {dict(counts)}")
    print("missed per follower and slot:", miss.sum(0).tolist())


if __name__ == "__main__":
    main()
