"""`python -m zson_jax.visualize run_dir=DIR episode=K|best|worst|random [group=unseen|seen] [scenes=test|val]
[checkpoint=STEP] [seed=S] [fps=3] [out=PREFIX]`: one evaluation episode of a trained run as a GIF (one frame
per step) and a PNG strip of some of its frames.

The episode is one of the run's own evaluation (its episode list, its eval_seed: the same actions its
eval.json counted); K counts within the class group. best: the successful episode with the highest SPL;
worst: the failed episode with the shortest path (the easiest one missed); random: one drawn with `seed`.
Each frame shows the top-down map with the trajectory so far and the field of view, the agent's 300 x 300
frame with the detected boxes labelled by class and cosine similarity to the target (the classes removed from
the input, the split's unseen ones, dashed), the target, the step's action and reward, and at the end the
outcome (success, L, SPL). Files: DIR/episode_<group>_<k>[_scenes=val].gif and .png (or PREFIX.gif/.png).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from zson_jax.errors import UserError, cli, exit_on_sigint

if __name__ == "__main__":
    exit_on_sigint("interrupted: nothing was written")

from zson_jax import evaluation as EV  # noqa: E402
from zson_jax.config import parse_overrides  # noqa: E402
from zson_jax.run import load_run  # noqa: E402

STRIP_FRAMES = 8


@dataclasses.dataclass
class VisConfig:
    run_dir: str = ""  # a training run's directory
    episode: str = "best"  # an index within the group, or best, worst, random
    group: str = "unseen"  # unseen or seen
    scenes: str = "test"  # test or val: which evaluation list the episode comes from
    checkpoint: int = -1  # -1: the latest
    seed: int = 0  # draws episode=random
    fps: float = 3.0  # frames per second of the GIF
    out: str = ""  # file prefix; default DIR/episode_<group>_<k>


def pick(choice: str, success, spl, L, seed: int) -> int:
    """An index into the group's episodes for episode=K|best|worst|random."""
    n = len(success)
    if choice == "best":
        ok = np.flatnonzero(success)
        if not len(ok):
            raise UserError("episode=best: no episode of this group succeeded; pass episode=K or worst")
        return int(ok[np.lexsort((-L[ok], -spl[ok]))[0]])  # highest SPL, then the longest path
    if choice == "worst":
        bad = np.flatnonzero(~success)
        if not len(bad):
            raise UserError("episode=worst: every episode of this group succeeded; pass episode=K or best")
        return int(bad[np.argsort(L[bad], kind="stable")[0]])
    if choice == "random":
        return int(np.random.default_rng(seed).integers(n))
    try:
        k = int(choice)
    except ValueError:
        raise UserError(f"episode={choice!r}: an index, best, worst or random")
    if not 0 <= k < n:
        raise UserError(f"episode={k}: the group has episodes 0..{n - 1}")
    return k


def decode(pose: int, offset: int):
    """A global pose -> (position index, rotation index, horizon index) within its scene."""
    from zson_jax.scenes import NUM_HOR, NUM_ROT

    local = pose - offset
    return local // (NUM_ROT * NUM_HOR), (local // NUM_HOR) % NUM_ROT, local % NUM_HOR


def render(frames_info: dict, out_prefix: Path, fps: float, bar=None) -> tuple[Path, Path]:
    """Draw every step of the episode; write the GIF and the strip."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    from zson_jax import geometry as geo
    from zson_jax.actions import ACTIONS
    from zson_jax.scenes import SceneGeometry, clean_positions, usable_objects
    from zson_jax.vocab import VOCAB_INDEX, vocab_class

    fi = frames_info
    raw = usable_objects(fi["raw"])
    positions, _ = clean_positions(raw)
    g = SceneGeometry(raw)
    rows, cos_t, target_name = fi["rows"], fi["cos_t"], fi["target"]
    target_type = VOCAB_INDEX.get(target_name, -1)
    views: dict[int, tuple] = {}
    images = []
    path_xz = []
    layout = None
    for t in range(fi["length"]):
        pos, rot, hor = fi["steps"][t]
        if pos not in views:
            views[pos] = g.visibility(positions[pos:pos + 1])
        vis, boxes = views[pos]
        visible = np.flatnonzero(vis[0, rot, hor])
        path_xz.append(positions[pos])
        fig, (ax, fr) = plt.subplots(1, 2, figsize=(11, 5.2), gridspec_kw={"width_ratios": [1.25, 1]})
        ax.scatter(positions[:, 0], positions[:, 1], s=4, c="0.8")
        for i, o in enumerate(g.objects):
            is_target = vocab_class(o.object_type) == target_type
            if is_target or i in visible:
                ax.add_patch(plt.Rectangle((o.lo[0], o.lo[2]), o.size[0], o.size[2], fill=is_target, alpha=0.6,
                                           ec="tab:green" if is_target else "tab:red",
                                           fc="tab:green" if is_target else "none", lw=1.2))
            elif o.size[0] * o.size[2] > 0.04:
                ax.add_patch(plt.Rectangle((o.lo[0], o.lo[2]), o.size[0], o.size[2], fill=False, ec="0.6", lw=0.4))
        p = np.array(path_xz)
        ax.plot(p[:, 0], p[:, 1], "-", color="tab:blue", lw=1.5)
        ax.plot(p[0, 0], p[0, 1], "s", color="tab:blue", ms=6)
        x, z = positions[pos]
        th = np.deg2rad(geo.ROTATIONS[rot])
        for a in (th - np.pi / 4, th + np.pi / 4):
            ax.plot([x, x + geo.VISIBILITY_DISTANCE * np.sin(a)], [z, z + geo.VISIBILITY_DISTANCE * np.cos(a)],
                    "-", color="tab:orange", lw=0.8)
        ax.plot([x], [z], "o", color="tab:orange", ms=7)
        ax.set_aspect("equal")
        ax.set_title(f"{raw.name}: find the {target_name} ({fi['group']}), step {t + 1} of {fi['length']}",
                     fontsize=10)
        ax.tick_params(labelsize=7)
        fr.set_xlim(0, geo.FRAME)
        fr.set_ylim(geo.FRAME, 0)
        fr.set_aspect("equal")
        fr.set_facecolor("0.96")
        for i in visible:
            c = vocab_class(g.objects[i].object_type)
            if c < 0:
                continue
            x1, y1, x2, y2 = boxes[0, rot, hor, i]
            kept = c in rows
            cs = float(cos_t[c])
            colour = "tab:green" if c == target_type else ("tab:red" if kept else "0.5")
            fr.add_patch(plt.Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, ec=colour, lw=1.2,
                                       ls="-" if kept else "--"))
            fr.text(x1 + 2, y1 + 9, f"{g.objects[i].object_type} {cs:.2f}" + ("" if kept else " (not input)"),
                    fontsize=6.5, color=colour)
        a, r = fi["actions"][t], fi["rewards"][t]
        fr.set_title(f"{geo.ROTATIONS[rot]:g} deg, horizon {30 * hor}: {ACTIONS[a]}, reward {r:+.2f}", fontsize=10)
        fr.set_xticks([])
        fr.set_yticks([])
        if t == fi["length"] - 1:
            outcome = "success" if fi["success"] else "failure"
            fig.text(0.5, 0.02, f"{outcome}: {fi['length']} steps, shortest path L = {fi['L']}, "
                     f"SPL = {fi['spl']:.2f}", ha="center", fontsize=11,
                     color="tab:green" if fi["success"] else "tab:red")
        # the frames share one layout: tight_layout's search, once, was a third of a frame's time
        if layout is None:
            fig.tight_layout(rect=(0, 0.05, 1, 1))
            sp = fig.subplotpars
            layout = dict(left=sp.left, right=sp.right, bottom=sp.bottom, top=sp.top, wspace=sp.wspace)
        else:
            fig.subplots_adjust(**layout)
        fig.canvas.draw()
        images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
        plt.close(fig)
        if bar is not None:
            bar.update(1)
    gif = out_prefix.with_suffix(".gif")
    # One palette for every frame, from the first and the last (the outcome's colours): mapping a frame to it is
    # several times faster than the median cut PIL runs per frame otherwise, and the frames' colours stay alike.
    w, h = images[0].size
    both = Image.new("RGB", (w, 2 * h))
    both.paste(images[0], (0, 0))
    both.paste(images[-1], (0, h))
    palette = both.quantize(method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    pal = [im.quantize(palette=palette, dither=Image.Dither.NONE) for im in images]
    pal[0].save(gif, save_all=True, append_images=pal[1:], duration=int(1000 / fps), loop=0)
    pick_ = np.unique(np.linspace(0, len(images) - 1, min(STRIP_FRAMES, len(images))).round().astype(int))
    scale = 0.5
    tw, th_ = int(w * scale), int(h * scale)
    cols = min(4, len(pick_))
    strip = Image.new("RGB", (tw * cols, th_ * (-(-len(pick_) // cols))), "white")
    for j, k in enumerate(pick_):
        strip.paste(images[k].resize((tw, th_)), ((j % cols) * tw, (j // cols) * th_))
    png = out_prefix.with_suffix(".png")
    strip.save(png)
    return gif, png


@cli
def main(argv) -> int:
    vcfg = parse_overrides(VisConfig, argv)
    if not vcfg.run_dir:
        raise UserError("pass run_dir=DIR (a training run)")
    if vcfg.group not in EV.GROUPS:
        raise UserError(f"group={vcfg.group!r}: must be unseen or seen")
    if not vcfg.fps > 0:
        raise UserError(f"fps={vcfg.fps}: must be positive")
    cfg, ex, steps, step, runner = load_run(Path(vcfg.run_dir), vcfg.checkpoint)
    g = EV.GROUPS.index(vcfg.group)
    episodes = ex.episodes(scenes=vcfg.scenes)
    if not (episodes["group"] == g).any():
        raise UserError(f"split {ex.split.name} has no {vcfg.group} targets")
    success, length, tr = EV.evaluate(runner.params, cfg.model, ex.static.model_options, ex.env_cfg, ex.env_params,
                                      episodes, seed=cfg.eval_seed, trace=True)
    idx = np.flatnonzero(episodes["group"] == g)
    L = episodes["L"][idx]
    spl = success[idx] * L / np.maximum(L, length[idx])
    k = pick(vcfg.episode, success[idx], spl, L, vcfg.seed)
    i = int(idx[k])
    from zson_jax.embeddings import cosine_matrix
    from zson_jax.ithor import read_package
    from zson_jax.vocab import TARGETS

    s = int(episodes["scene"][i])
    name = ex.info["scenes"][s]
    target = int(np.asarray(ex.bank.target_id)[s, episodes["slot"][i]])
    offset = int(np.asarray(ex.bank.pose_offset)[s])
    n = int(length[i])
    info = {"raw": read_package(ex.info["package"])[name], "rows": set(ex.split.rows), "target": TARGETS[target], "group": vcfg.group,
            "cos_t": cosine_matrix(cfg.glove or None)[:, target], "length": n,
            "steps": [decode(int(p), offset) for p in tr["pose"][:n, i]], "actions": tr["action"][:n, i].tolist(),
            "rewards": tr["reward"][:n, i].tolist(), "success": bool(success[i]), "L": int(L[k]),
            "spl": float(spl[k])}
    tag = EV.scenes_tag(vcfg.scenes)
    prefix = Path(vcfg.out) if vcfg.out else Path(vcfg.run_dir) / f"episode_{vcfg.group}_{k}{tag}"
    prefix.parent.mkdir(parents=True, exist_ok=True)
    from tqdm import tqdm

    with tqdm(total=n, unit="frame", dynamic_ncols=True, disable=None) as bar:
        gif, png = render(info, prefix, vcfg.fps, bar)
    print(f"{vcfg.group} episode {k} of {len(idx)} ({name}, {TARGETS[target]}): "
          f"{'success' if success[i] else 'failure'} in {n} steps, L = {int(L[k])}, SPL = {float(spl[k]):.2f}")
    print(f"wrote {gif} and {png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
