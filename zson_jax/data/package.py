"""Regenerate the packaged data files from the raw data: `python -m zson_jax.data.package [RAW_DIR]`.

RAW_DIR defaults to ../shared/data (relative to the repository root). Writes, byte-reproducibly:
- zson_jax/data/ithor_scenes.json.gz: per floorplan, the object boxes and states that the compiler needs,
  and both reachable-position sets (grid units);
- zson_jax/data/glove_thorv1_300.txt, objects_101.txt, mjolnir_adjacency_101.tsv (MJOLNIR-o's object graph)
  and mjolnir_c2p_prob.json (its hierarchical reward's child-to-parent probabilities): copied unchanged.
"""

from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

from zson_jax.errors import UserError, cli
from zson_jax.ithor import load_raw_scene, write_package
from zson_jax.vocab import ALL_SCENES

HERE = Path(__file__).resolve().parent
DEFAULT_RAW = HERE.parent.parent.parent / "shared" / "data"
COPIED = {f"semantics/{name}": name for name in ("glove_thorv1_300.txt", "objects_101.txt",
                                                 "mjolnir_adjacency_101.tsv", "mjolnir_c2p_prob.json")}


def regenerate(raw_dir: Path, out_dir: Path = HERE) -> list[Path]:
    scenes = [load_raw_scene(raw_dir, s) for s in ALL_SCENES]
    provenance = {
        "objects": "AI2-THOR 5.0.0 event.metadata['objects'] after controller.reset (github.com/Kajiih/rl_ai2thor,"
                   " commit 5907c985), MIT",
        "reachable_alfred": "ALFRED gen/layouts (github.com/askforalfred/alfred, commit f91f4c0c), MIT",
        "reachable_allenact": "AllenAct iTHOR PointNav episodes' on-grid points (github.com/prithv1/allenact,"
                              " commit aecea11e), MIT",
        "raw_sha256": {s: hashlib.sha256((raw_dir / "ithor" / "objects" / f"{s}.json").read_bytes()).hexdigest()[:16]
                       for s in ALL_SCENES},
    }
    out = [out_dir / "ithor_scenes.json.gz"]
    write_package(scenes, out[0], provenance)
    for src, dst in COPIED.items():
        shutil.copyfile(raw_dir / src, out_dir / dst)
        out.append(out_dir / dst)
    return out


@cli
def main(argv) -> int:
    raw = Path(argv[0]) if argv else DEFAULT_RAW
    if not (raw / "ithor" / "objects").is_dir():
        raise UserError(f"raw data directory {raw} has no ithor/objects folder")
    for p in regenerate(raw):
        print(f"wrote {p} ({p.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
