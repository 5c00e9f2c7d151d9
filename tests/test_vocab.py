import gzip
import json

import pytest

from zson_jax import vocab as V
from zson_jax.errors import UserError
from zson_jax.ithor import package_path

# 5.0 types that have no sensible alias: they occlude but are never detected.
NOT_DETECTED = {"AluminumFoil", "Desktop", "DogBed", "Dumbbell", "Faucet", "GarbageBag", "LaundryHamper",
                "RoomDecor", "ShowerCurtain", "ShowerHead", "TableTopDecor", "VacuumCleaner"}


def scene_types():
    doc = json.loads(gzip.decompress(package_path().read_bytes()))
    return {o[1] for s in doc["scenes"].values() for o in s["objects"]}


def test_vocabulary_and_targets():
    assert len(V.VOCAB) == 101 and V.VOCAB[0] == "AlarmClock" and V.VOCAB[-1] == "WineBottle"
    assert len(V.TARGETS) == 22 and all(t in V.VOCAB_INDEX for t in V.TARGETS)
    assert len(V.TRAIN_SCENES) == 80 and len(V.TEST_SCENES) == 40
    assert V.room_of_scene("FloorPlan21") == "Kitchen" and V.room_of_scene("FloorPlan430") == "Bathroom"


def test_alias_table_covers_every_50_type():
    types = scene_types()
    assert all(a in V.VOCAB_INDEX for a in V.ALIASES.values())
    assert all(k not in V.VOCAB_INDEX for k in V.ALIASES)  # an alias never shadows a vocabulary name
    unmapped = {t for t in types if V.vocab_class(t) < 0} - {"Floor"}
    assert unmapped == NOT_DETECTED
    assert V.vocab_class("DiningTable") == V.VOCAB_INDEX["TableTop"]
    assert V.vocab_class("SideTable") == V.VOCAB_INDEX["NightStand"]
    assert V.vocab_class("Toaster") == V.VOCAB_INDEX["Toaster"]
    # every vocabulary type is reached by some 5.0 type, directly or through an alias
    reached = {V.vocab_class(t) for t in types}
    assert set(range(101)) - reached == {V.VOCAB_INDEX[n] for n in ("Cart", "Lamp")}
    assert all(t in types for t in V.TARGETS)


@pytest.mark.parametrize("name,rows,unseen", [("18_4", 97, 4), ("14_8", 93, 8), ("normal", 101, 0)])
def test_splits(name, rows, unseen):
    s = V.parse_split(name)
    assert len(s.rows) == rows and len(s.unseen) == unseen and len(s.seen) == 22 - unseen
    assert all(V.VOCAB[i] not in s.unseen for i in s.rows)


def test_custom_split_and_errors():
    s = V.parse_split("Laptop, Toaster")
    assert s.unseen == ("Toaster", "Laptop") and len(s.rows) == 99
    assert s.group("unseen", "Kitchen") == ("Toaster",) and "Toaster" not in s.group("seen", "Kitchen")
    with pytest.raises(UserError, match="did you mean: Toaster"):
        V.parse_split("Toastr")
    with pytest.raises(UserError, match="did you mean: 14_8"):
        V.parse_split("14-8")
    with pytest.raises(UserError, match="without seen targets"):
        V.parse_split("Mirror,ToiletPaper,SoapBar,Towel,SprayBottle")
