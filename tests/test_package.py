"""The packaged data files are exactly what the regeneration script makes from the raw data."""

import gzip
from pathlib import Path

import pytest

from zson_jax.data.package import DEFAULT_RAW, regenerate
from zson_jax.errors import UserError
from zson_jax.ithor import package_path, read_package

PACKAGED = Path(package_path()).parent


@pytest.mark.skipif(not (DEFAULT_RAW / "ithor" / "objects").is_dir(),
                    reason=f"raw data not at {DEFAULT_RAW} (it sits beside the repository in the workspace)")
def test_regeneration_reproduces_packaged_files(tmp_path):
    for path in regenerate(DEFAULT_RAW, tmp_path):
        assert path.read_bytes() == (PACKAGED / path.name).read_bytes(), path.name


def test_corrupted_scene_file(tmp_path):
    bad = tmp_path / "scenes.json.gz"
    bad.write_bytes(b"not gzip")
    with pytest.raises(UserError, match="corrupted scene file"):
        read_package(bad)
    bad.write_bytes(gzip.compress(b'{"format": 1, "scenes": {}}'))
    with pytest.raises(UserError, match="120 scenes missing"):
        read_package(bad)
    with pytest.raises(UserError, match="missing or corrupted"):
        read_package(tmp_path / "absent.json.gz")
