"""Pictures: a scene's top-down map beside the camera frame of one pose, and optionally ZS-Baseline's view grid of
that pose (`python -m zson_jax.scenes show [--grid]`)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from zson_jax import geometry as geo  # noqa: E402
from zson_jax.ithor import RawScene  # noqa: E402
from zson_jax.scenes import SceneGeometry, clean_positions, find_pose, pose_index, usable_objects  # noqa: E402


def draw_grid(ax, tokens, depth):
    """ZS-Baseline's 7 x 7 view grid: each cell coloured by its token and labelled with its class and depth."""
    from zson_jax import viewgrid
    from zson_jax.vocab import VOCAB

    n = viewgrid.CELLS
    names = {viewgrid.WALL: "wall", viewgrid.FLOOR: "floor", viewgrid.OTHER: "other"}
    tok = tokens.reshape(n, n).astype(int)
    cmap = plt.get_cmap("tab20")
    colours = np.array([cmap(t % 20) for t in tok.ravel()]).reshape(n, n, 4)
    colours[tok == viewgrid.WALL] = (0.85, 0.85, 0.85, 1)
    colours[tok == viewgrid.FLOOR] = (0.6, 0.5, 0.4, 1)
    ax.imshow(colours, extent=(0, geo.FRAME, geo.FRAME, 0))
    step = geo.FRAME / n
    for i in range(n):
        for j in range(n):
            t = tok[i, j]
            label = names.get(t) or VOCAB[t - viewgrid.FIRST_CLASS]
            ax.text((j + 0.5) * step, (i + 0.45) * step, label[:10], fontsize=5.5, ha="center", va="center")
            ax.text((j + 0.5) * step, (i + 0.75) * step, f"{float(depth.reshape(n, n)[i, j]):.1f} m", fontsize=5,
                    ha="center", va="center", color="0.2")
    ax.set_xlim(0, geo.FRAME)
    ax.set_ylim(geo.FRAME, 0)
    ax.set_aspect("equal")
    ax.set_title("ZS-Baseline view grid: first object per cell, depth")


def show_pose(raw: RawScene, pose=None, out=None, grid: bool = False) -> Path:
    raw = usable_objects(raw)
    positions, _ = clean_positions(raw)
    if pose is None:  # a default pose: the middle position, facing +z, looking ahead
        mid = positions[np.argmin(np.linalg.norm(positions - positions.mean(0), axis=1))]
        pose = (float(mid[0]), float(mid[1]), 0.0, 0.0)
    pos, r, h = find_pose(positions, *pose)
    g = SceneGeometry(raw)
    vis, boxes = g.visibility(positions[pos:pos + 1])
    visible = np.flatnonzero(vis[0, r, h])
    fig, axes = plt.subplots(1, 3 if grid else 2, figsize=(20 if grid else 14, 6.5))
    ax, fr = axes[0], axes[1]
    ax.scatter(positions[:, 0], positions[:, 1], s=6, c="0.7", label="reachable")
    for i, o in enumerate(g.objects):
        vis_i = i in visible
        ax.add_patch(plt.Rectangle((o.lo[0], o.lo[2]), o.size[0], o.size[2], fill=False, lw=1.5 if vis_i else 0.5,
                                   ec="tab:red" if vis_i else ("tab:gray" if g.hidden[i] else "tab:blue")))
        if o.size[0] * o.size[2] > 0.04 or vis_i:
            ax.text(o.center[0], o.center[2], o.object_type, fontsize=5, ha="center", color="k" if vis_i else "0.4")
    x, z = positions[pos]
    th = np.deg2rad(geo.ROTATIONS[r])
    for a in (th - np.pi / 4, th + np.pi / 4):  # 90 degree field of view, drawn out to the 1.5 m range
        ax.plot([x, x + geo.VISIBILITY_DISTANCE * np.sin(a)], [z, z + geo.VISIBILITY_DISTANCE * np.cos(a)], "g-")
    arc = np.linspace(th - np.pi / 4, th + np.pi / 4, 30)
    ax.plot(x + geo.VISIBILITY_DISTANCE * np.sin(arc), z + geo.VISIBILITY_DISTANCE * np.cos(arc), "g:")
    ax.plot([x], [z], "go")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"{raw.name}: red visible, blue other, gray inside a closed receptacle")
    fr.set_xlim(0, geo.FRAME)
    fr.set_ylim(geo.FRAME, 0)
    fr.set_aspect("equal")
    fr.set_facecolor("0.95")
    for i in visible:
        x1, y1, x2, y2 = boxes[0, r, h, i]
        fr.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, ec="tab:red"))
        fr.text(x1 + 2, y1 + 8, g.objects[i].object_type, fontsize=7, color="tab:red")
    fr.set_title(f"frame at x={pose[0]} z={pose[1]} rotation={pose[2]:g} horizon={pose[3]:g}")
    if grid:
        from zson_jax.viewgrid import scene_grids

        tokens, depth = scene_grids(raw, positions[pos:pos + 1])
        draw_grid(axes[2], tokens[pose_index(0, r, h)], depth[pose_index(0, r, h)])
    fig.tight_layout()
    out = Path(out) if out else Path(f"{raw.name}_{pose[0]:g}_{pose[1]:g}_{pose[2]:g}_{pose[3]:g}.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
