import numpy as np
import pytest

from zson_jax.embeddings import class_matrix, cosine_matrix, read_glove, split_camel
from zson_jax.errors import UserError
from zson_jax.vocab import TARGET_INDEX, VOCAB, VOCAB_INDEX


def test_packaged_vectors():
    v = read_glove()
    assert len(v) == 106 and all(x.shape == (300,) for x in v.values())
    assert all(n in v for n in VOCAB)
    # the release's known duplicate pairs
    np.testing.assert_array_equal(v["PepperShaker"], v["SaltShaker"])


def test_cosine_matrix_against_numpy():
    c = cosine_matrix()
    assert c.shape == (101, 22) and c.dtype == np.float32
    v = read_glove()
    a, b = v["Microwave"], v["Toaster"]
    ref = a @ b / np.linalg.norm(a) / np.linalg.norm(b)
    assert c[VOCAB_INDEX["Microwave"], TARGET_INDEX["Toaster"]] == pytest.approx(ref, abs=1e-6)
    assert c[VOCAB_INDEX["Toaster"], TARGET_INDEX["Toaster"]] == pytest.approx(1.0, abs=1e-6)


def test_generic_glove_file_words_mean(tmp_path):
    rng = np.random.default_rng(0)
    words = sorted({w for n in VOCAB for w in split_camel(n)})
    vecs = {w: rng.normal(size=4) for w in words}
    f = tmp_path / "glove.4d.txt"
    f.write_text("".join(f"{w} {' '.join(repr(float(x)) for x in vecs[w])}\n" for w in words))
    m = class_matrix(["CoffeeMachine", "Toaster"], f)
    np.testing.assert_allclose(m[0], (vecs["coffee"] + vecs["machine"]) / 2)
    np.testing.assert_allclose(m[1], vecs["toaster"])
    assert cosine_matrix(f).shape == (101, 22)
    f.write_text("coffee 1 2 3 4\n")
    with pytest.raises(UserError, match="lacks class 'CoffeeMachine'.*machine"):
        class_matrix(["CoffeeMachine"], f)
    f.write_text("coffee 1 2 x 4\n")
    with pytest.raises(UserError, match="malformed word-vector file"):
        read_glove(f)


def test_split_camel():
    assert split_camel("TVStand") == ["tv", "stand"]
    assert split_camel("CD") == ["cd"]
    assert split_camel("ToiletPaperRoll") == ["toilet", "paper", "roll"]
