"""The compiled scenes in the offline layout that the SAVN-family code reads (SAVN, MJOLNIR, SSNet, VTNet:
their `OfflineControllerWithSmallRotation`), one directory per floorplan:

- grid.json: the reachable positions, [{"x", "y", "z"}, ...] (y: AI2-THOR's standing agent height, AGENT_Y);
- graph.json: the pose graph in networkx's node-link form (directed; node ids are the release's state strings
  "x|z|rotation|horizon" with x, z to 2 decimals); one edge per action that changes the pose;
- visible_object_map.json: objectId -> the states from which the object is visible (the same visibility test
  as the bank's detections and success);
- objects_bb.json: state -> {objectType: [x1, y1, x2, y2, ...]} the 300 x 300 frame boxes of the visible
  objects (several instances of a type one after another), what MJOLNIR's and SSNet's `list_from_raw_obj`
  read.

images.hdf5 (the ResNet features of rendered frames) needs the AI2-THOR renderer and is not written; the
released SSNet and MJOLNIR-o models do not read it, but their controller opens it: give it an empty HDF5 file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from zson_jax import geometry as geo
from zson_jax.actions import ACTIONS, DONE
from zson_jax.ithor import RawScene
from zson_jax.scenes import NUM_HOR, NUM_ROT, SceneGeometry, clean_positions, transitions, usable_objects

AGENT_Y = 0.9009997  # the agent's y on iTHOR floors (metadata["agent"]["position"]["y"])
FILES = ("grid.json", "graph.json", "visible_object_map.json", "objects_bb.json")


def state_name(x: float, z: float, rot: int, hor: int) -> str:
    """The release's ThorAgentState string: "{x:0.2f}|{z:0.2f}|{rotation:d}|{horizon:d}"."""
    return f"{x:0.2f}|{z:0.2f}|{int(geo.ROTATIONS[rot])}|{30 * hor}"


def export_scene(raw: RawScene, out: Path) -> dict:
    """Write one floorplan's four files under out/<scene>/; returns their sizes in bytes."""
    raw = usable_objects(raw)
    positions, _ = clean_positions(raw)
    nxt = transitions(positions)
    names = [state_name(x, z, r, h) for x, z in positions for r in range(NUM_ROT) for h in range(NUM_HOR)]
    d = out / raw.name
    d.mkdir(parents=True, exist_ok=True)
    grid = [{"x": round(float(x), 2), "y": AGENT_Y, "z": round(float(z), 2)} for x, z in positions]
    links = [{"source": names[p], "target": names[q], "action": ACTIONS[a]}
             for p in range(len(names)) for a in range(len(ACTIONS)) if a != DONE
             for q in [int(nxt[p, a])] if q != p]
    graph = {"directed": True, "multigraph": False, "graph": {}, "nodes": [{"id": n} for n in names],
             "links": links}
    g = SceneGeometry(raw)
    vis, boxes = g.visibility(positions)  # (P, 8, 2, O), (P, 8, 2, O, 4)
    vis = vis.reshape(len(names), -1)
    boxes = boxes.reshape(len(names), -1, 4)
    visible = {o.object_id: [names[p] for p in np.flatnonzero(vis[:, i])] for i, o in enumerate(g.objects)}
    visible = {k: v for k, v in visible.items() if v}
    bb = {}
    for p, n in enumerate(names):
        per_type: dict[str, list] = {}
        for i in np.flatnonzero(vis[p]):
            per_type.setdefault(g.objects[i].object_type, []).extend(round(float(v), 1) for v in boxes[p, i])
        bb[n] = per_type
    sizes = {}
    for name, doc in zip(FILES, (grid, graph, visible, bb)):
        text = json.dumps(doc, separators=(",", ":"))
        (d / name).write_text(text)
        sizes[name] = len(text)
    return sizes
