"""The ArUco detector against the exact projection on a seeded grid: missed detections, false
positives and pixel error (``visform_env.camera_image``; docs/vision.md).

    python scripts/detector_grid.py [--seeds 4] [--out docs/vision]

Grid: leader range x signed bearing (of the camera's half field of view) x occlusion (no third
robot near the line of sight; a third robot's body 0.35 m (grazing) or 0.15 m beside it, or on
it, at 30% of the way) x image size x image degradation, ``--seeds`` seeded draws a cell (the
follower's heading, the leader's heading and a +-5% range jitter). Robots as in
``paper_triangle`` (R2 watches R1; R3 the occluder), 0.3 m markers of DICT_4X4_50, the
paper's 640 x 480 camera sampled at each image size.

For each frame: the truth (eq. 6's pixel, in the image, occluded by a body per
``visform_env.occlusion``) and what the detector reports for R1. ``missed``: R1 in view and not
occluded, no detection; ``false positive``: a detection of an id that is no robot in view, or of
R1 where it is not in view, or > 5 model pixels from its projection; ``error``: the detection's
distance from eq. (6)'s pixel in the model's pixels (640 x 480). Writes
``detector_grid.csv`` (one row a frame), ``detector_grid.md`` (the table, by image size and
degradation, and the bounds derived for the contract) and ``detector_grid.png``.
"""

from __future__ import annotations

import argparse
import csv
import io
import math
from pathlib import Path

import numpy as np

from visform_env.camera import in_image, project, relative_body
from visform_env.camera_image import ImageCamera, MarkerDetector
from visform_env.core import FormationCore
from visform_env.io import atomic_write
from visform_env.occlusion import occluded
from visform_env.scenario import load_scenario
from visform_env.tables import markdown_table

RANGES = (1.0, 2.0, 3.0, 4.5)
BEARINGS = (-0.9, -0.5, 0.0, 0.5, 0.9)  # of the half field of view
OCCLUSION = {"none": None, "grazing": 0.35, "beside": 0.15, "on_line": 0.0}
SIZES = ((160, 120), (320, 240), (640, 480))
DEGRADATION = {
    "clean": {},
    "noise10": {"noise_std": 10.0},
    "blur1+noise10+light": {"noise_std": 10.0, "blur_sigma": 1.0, "lighting": 0.3},
}
#: a detection further than this from the projection (model pixels) is a false positive
FP_DISTANCE = 5.0


def grid_poses(rng: np.random.Generator, rng_m: float, bearing: float, occ: float | None,
               fov: float) -> np.ndarray:  # fmt: skip
    """Poses ``(3, 3)`` of R1 (watched), R2 (camera) and R3 (occluder) for one grid cell."""
    psi = rng.uniform(-math.pi, math.pi)
    r = rng_m * rng.uniform(0.95, 1.05)
    phi = psi + bearing * fov
    leader = np.array([r * math.cos(phi), r * math.sin(phi), rng.uniform(-math.pi, math.pi)])
    camera = np.array([0.0, 0.0, psi])
    if occ is None:  # far behind the camera, out of the picture
        occluder = np.array([-20 * math.cos(psi), -20 * math.sin(psi), 0.0])
    else:
        side = 1 if rng.random() < 0.5 else -1
        along = 0.3 * r
        occluder = np.array([along * math.cos(phi) - side * occ * math.sin(phi),
                             along * math.sin(phi) + side * occ * math.cos(phi), 0.0])  # fmt: skip
    return np.stack((leader, camera, occluder))


def run(seeds: int) -> list[dict]:
    rows = []
    for (w, h) in SIZES:
        for deg_name, deg in DEGRADATION.items():
            cfg = load_scenario("paper_triangle", image={"observation": "image", "width": w,
                                "height": h, **deg}, camera={"occlusion": True})  # fmt: skip
            core = FormationCore(cfg)
            cam = ImageCamera(cfg, core.names, np.array([1]), core.leader)
            det = MarkerDetector(cam)
            intr = cfg.camera.intrinsics()
            fov = math.radians(cfg.camera.fov_deg)
            cells = [(r, be, on, s) for r in RANGES for be in BEARINGS for on in OCCLUSION
                     for s in range(seeds)]  # fmt: skip
            poses = np.stack([
                grid_poses(np.random.default_rng([s, int(10 * r), int(10 * be) + 10,
                                                  list(OCCLUSION).index(on)]), r, be,
                           OCCLUSION[on], fov)
                for r, be, on, s in cells])  # fmt: skip
            rngs = [np.random.default_rng([7, k]) for k in range(len(cells))]
            images = cam.render(poses, rngs)
            rel = relative_body(poses[:, 1], poses[:, 0, :2])
            pix, front = project(rel, intr)
            vis = in_image(pix, front, intr)
            occ = occluded(poses, np.array([1]), np.array([[0, 0]]), np.array([[True, False]]),
                           core.radius, core.body_height, cfg.bodies.camera_height,
                           intr.feature_height)[:, 0, 0]  # fmt: skip
            # the occluder's marker in view: an R3 detection is then no false positive
            rel3 = relative_body(poses[:, 1], poses[:, 2, :2])
            p3, f3 = project(rel3, intr)
            vis3 = in_image(p3, f3, intr)
            # the marker's black square wholly inside the image (its four corners)
            half = cfg.image.marker_size / 2
            nrm = rel / np.hypot(*rel.T)[:, None]
            inside = vis.copy()
            for du in (-half, half):
                for dz in (-half, half):
                    corner = rel + du * np.stack((nrm[:, 1], -nrm[:, 0]), -1)
                    pc, fc = project(corner, intr)
                    pc[:, 1] *= (intr.feature_height + dz) / intr.feature_height
                    inside &= in_image(pc, fc, intr)
            px_cell = cfg.image.marker_size / np.hypot(*rel.T) * intr.a_m * w / cfg.camera.width
            for k, (r, be, on, s) in enumerate(cells):
                found = det.detect_frame(images[k, 0])
                got = 0 in found
                err = float(np.hypot(*(found[0] - pix[k]))) if got else math.nan
                wrong = [i for i in found if i not in (0, 2) or (i == 2 and not vis3[k])]
                fp = len(wrong) + int(got and (not vis[k] or err > FP_DISTANCE))
                rows.append({
                    "width": w, "height": h, "degradation": deg_name, "range": r,
                    "bearing": be, "occlusion": on, "seed": s, "visible": bool(vis[k]),
                    "marker_inside": bool(inside[k]),
                    "occluded": bool(occ[k]), "detected": got, "false_positives": fp,
                    "error_px": err, "dm": float(found[0][0] - pix[k, 0]) if got else math.nan,
                    "dn": float(found[0][1] - pix[k, 1]) if got else math.nan,
                    "px_per_cell": float(px_cell[k] / cfg.image.cells),
                })  # fmt: skip
    return rows


def summarise(rows: list[dict]) -> str:
    """The markdown tables: by image size and degradation, and by occlusion condition."""
    head = ["image", "degradation", "frames", "in view, unoccluded", "missed %",
            "missed % (marker inside, no third robot near)", "occluded, detected", "false pos.",
            "err median px", "err p95 px", "err p99 px", "err max px"]  # fmt: skip
    body = []
    for (w, h) in SIZES:
        for deg in DEGRADATION:
            sel = [r for r in rows if r["width"] == w and r["degradation"] == deg]
            want = [r for r in sel if r["visible"] and not r["occluded"]]
            free = [r for r in want if r["marker_inside"] and r["occlusion"] == "none"]
            missed = sum(not r["detected"] for r in want)
            missed_free = sum(not r["detected"] for r in free)
            occ_det = sum(r["detected"] for r in sel if r["visible"] and r["occluded"])
            fp = sum(r["false_positives"] for r in sel)
            e = np.array([r["error_px"] for r in want if r["detected"]])
            q = (np.percentile(e, [50, 95, 99]).tolist() + [e.max()]) if e.size else [math.nan] * 4
            body.append([f"{w}x{h}", deg, str(len(sel)), str(len(want)),
                         f"{100 * missed / max(1, len(want)):.1f}",
                         f"{100 * missed_free / max(1, len(free)):.1f} of {len(free)}",
                         str(occ_det), str(fp), *(f"{x:.2f}" for x in q)])  # fmt: skip
    by_place = []
    for (w, h) in SIZES:
        cells = []
        for on in OCCLUSION:
            sel = [r for r in rows if r["width"] == w and r["occlusion"] == on and r["visible"]
                   and not r["occluded"] and r["marker_inside"]]  # fmt: skip
            miss = sum(not r["detected"] for r in sel)
            cells.append(f"{100 * miss / max(1, len(sel)):.1f} of {len(sel)}")
        by_place.append([f"{w}x{h}", *cells])
    lines = [*markdown_table(head, body), "", "Missed % by the third robot's place (in view and "
             "unoccluded by a body per `visform_env.occlusion`, marker inside the image, all "
             "degradations):", "", *markdown_table(["image", *OCCLUSION], by_place)]  # fmt: skip
    return "".join(line + "\n" for line in lines)


def bounds(rows: list[dict], width: int, min_cell_px: float) -> dict[str, float]:
    """Per-axis error std and percentiles, and the miss rate, over the frames of ``width``
    whose marker covers at least ``min_cell_px`` image pixels a cell (what ``check_image``
    admits), wholly inside the image with no third robot near the line of sight, all
    degradations (a marker hidden by another robot or cut by the border is a missed frame
    the contract's ``missed_frames`` covers, not pixel noise)."""
    sel = [r for r in rows if r["width"] == width and r["visible"] and not r["occluded"]
           and r["marker_inside"] and r["occlusion"] == "none"
           and r["px_per_cell"] >= min_cell_px]  # fmt: skip
    det = [r for r in sel if r["detected"]]
    d = np.array([[r["dm"], r["dn"]] for r in det])
    axis = np.abs(d).ravel()
    return {"frames": len(sel), "detected": len(det),
            "miss_rate": 1 - len(det) / max(1, len(sel)),
            "std_px": float(d.std(axis=0).max()) if len(det) else math.nan,
            "axis_p99_px": float(np.percentile(axis, 99)) if len(det) else math.nan,
            "axis_max_px": float(axis.max()) if len(det) else math.nan}  # fmt: skip


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    edges = np.array([0, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3, 4, 6, 10, 20])
    for deg, mk in zip(DEGRADATION, ("o", "s", "^"), strict=True):
        sel = [r for r in rows if r["visible"] and not r["occluded"] and r["degradation"] == deg
               and r["marker_inside"] and r["occlusion"] != "beside"]  # fmt: skip
        ppc = np.array([r["px_per_cell"] for r in sel])
        got = np.array([r["detected"] for r in sel])
        err = np.array([r["error_px"] * r["width"] / 640 for r in sel])  # image pixels
        mids, rate, e95 = [], [], []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            m = (ppc >= lo) & (ppc < hi)
            if m.sum() >= 5:
                mids.append(math.sqrt(max(lo, 0.25) * hi))
                rate.append(got[m].mean())
                ok = m & got
                e95.append(np.percentile(err[ok], 95) if ok.sum() >= 3 else math.nan)
        a1.plot(mids, rate, marker=mk, label=deg)
        a2.plot(mids, e95, marker=mk, label=deg)
    for ax in (a1, a2):
        ax.set_xscale("log")
        ax.set_xlabel("image pixels a marker cell")
        ax.axvline(1.5, color="0.5", ls="--", lw=1)
        ax.grid(alpha=0.3)
    a1.set_ylabel("detection rate (marker in view, unhidden)")
    a2.set_ylabel("p95 centre error (image px)")
    a1.legend(fontsize=8)
    fig.suptitle("OpenCV ArUco on rendered images vs eq. (6) (scripts/detector_grid.py)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write(path, lambda fh: fh.write(buf.getvalue()), mode="wb")


def read_rows(path: Path) -> list[dict]:
    """The rows ``run`` returned, from the CSV it wrote."""
    conv = {"True": True, "False": False}
    rows = []
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            row = {}
            for k, v in r.items():
                if v in conv:
                    row[k] = conv[v]
                elif k in ("degradation", "occlusion"):
                    row[k] = v
                else:
                    row[k] = float(v) if "." in v or v == "nan" else int(v)
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=4)
    p.add_argument("--out", default="docs/vision")
    p.add_argument("--from-csv", action="store_true",
                   help="summarise and plot OUT/detector_grid.csv again instead of rendering")
    a = p.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = read_rows(out / "detector_grid.csv") if a.from_csv else run(a.seeds)
    if not a.from_csv:
        buf = io.StringIO()
        wr = csv.DictWriter(buf, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
        atomic_write(out / "detector_grid.csv", lambda fh: fh.write(buf.getvalue()))
    table = summarise(rows)
    from visform_env.config_sensing import MIN_CELL_PX

    lines = [f"# Detector grid\n\nGenerated by `python scripts/detector_grid.py --seeds "
             f"{a.seeds}`: {len(rows)} frames.\n\n", table, "\n## Bounds for the contract "
             f"(frames admitted by `check_image`, >= {MIN_CELL_PX} px a cell)\n\n"]  # fmt: skip
    for (w, _h) in SIZES:
        bd = bounds(rows, w, MIN_CELL_PX)
        lines.append(f"- {w} px wide: {bd['frames']} frames, miss rate "
                     f"{100 * bd['miss_rate']:.1f}%; per-axis error std {bd['std_px']:.2f} px, "
                     f"p99 {bd['axis_p99_px']:.2f} "
                     f"px, max {bd['axis_max_px']:.2f} px (model pixels)\n")  # fmt: skip
    text = "".join(lines)
    atomic_write(out / "detector_grid.md", lambda fh: fh.write(text))
    plot(rows, out / "detector_grid.png")
    print(text)


if __name__ == "__main__":
    main()
