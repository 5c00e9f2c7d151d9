"""Word vectors (GloVe text format) and the vocabulary x target cosine-similarity matrix."""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

import numpy as np

from zson_jax.errors import UserError
from zson_jax.recent import Recent, file_key
from zson_jax.vocab import TARGETS, VOCAB

DEFAULT_GLOVE = "glove_thorv1_300.txt"  # the 106 300-d vectors MJOLNIR and SSNet used, packaged


def read_glove(path: str | Path | None = None) -> dict[str, np.ndarray]:
    """Read a GloVe text file (`word v1 ... vD` per line) into {word: float64 vector}."""
    if path is None:
        text = resources.files("zson_jax.data").joinpath(DEFAULT_GLOVE).read_text()
        where = f"packaged {DEFAULT_GLOVE}"
    else:
        try:
            text = Path(path).read_text(encoding="utf-8", errors="replace")
        except OSError as e:
            raise UserError(f"cannot read word-vector file {path}: {e.strerror}")
        where = str(path)
    vectors: dict[str, np.ndarray] = {}
    dim = None
    for lineno, line in enumerate(text.splitlines(), 1):
        parts = line.rstrip().split(" ")
        if len(parts) < 2:
            continue
        try:
            vec = np.array(parts[1:], dtype=np.float64)
        except ValueError:
            raise UserError(f"malformed word-vector file {where}: line {lineno} is not 'word v1 ... vD'")
        if dim is None:
            dim = vec.size
        elif vec.size != dim:
            raise UserError(f"malformed word-vector file {where}: line {lineno} has {vec.size} values, not {dim}")
        vectors.setdefault(parts[0], vec)
    if not vectors:
        raise UserError(f"word-vector file {where} holds no vectors")
    return vectors


def split_camel(name: str) -> list[str]:
    """'CoffeeMachine' -> ['coffee', 'machine']; 'TVStand' -> ['tv', 'stand']; 'CD' -> ['cd']."""
    return [w.lower() for w in re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+", name)]


def class_vector(vectors: dict[str, np.ndarray], name: str, where: str = "word-vector file") -> np.ndarray:
    """The vector of a type name: its own entry (as written, or lower-cased), else the mean of its words'."""
    for key in (name, name.lower()):
        if key in vectors:
            return vectors[key]
    words = split_camel(name)
    missing = [w for w in words if w not in vectors]
    if not words or missing:
        raise UserError(f"{where} lacks class {name!r} (and its words {', '.join(missing or [name])})")
    return np.mean([vectors[w] for w in words], axis=0)


# read_glove's last files by contents: a split's arrays read the vectors several times (the cosines, the rows'
# words, a model's tables), and a full GloVe file takes seconds to parse. An unreadable file is not kept.
_VECTORS = Recent(2)


def class_matrix(names, path: str | Path | None = None) -> np.ndarray:
    key = file_key(path)
    vectors = _VECTORS.get(key) or _VECTORS.put(key, read_glove(path))
    where = f"word-vector file {path}" if path else "packaged word-vector file"
    return np.stack([class_vector(vectors, n, where) for n in names])


def cosine_matrix(path: str | Path | None = None) -> np.ndarray:
    """(101 vocabulary rows, 22 targets) cosine similarities, float32."""
    v = class_matrix(VOCAB, path)
    t = class_matrix(TARGETS, path)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    return (v @ t.T).astype(np.float32)
