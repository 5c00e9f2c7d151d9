"""Vocabulary, targets, splits, scenes and the AI2-THOR 5.0 -> vocabulary alias table (SPEC sections 1-3).

Everything here is plain data; `Split` is what the environment and the evaluator consume.
"""

from __future__ import annotations

import dataclasses
from importlib import resources

from zson_jax.errors import UserError, closest

# The 101-type detection vocabulary in the order of the detection matrix (MJOLNIR / SSNet objects.txt).
VOCAB: tuple[str, ...] = tuple(
    line.strip()
    for line in resources.files("zson_jax.data").joinpath("objects_101.txt").read_text().splitlines()
    if line.strip()
)
VOCAB_INDEX = {name: i for i, name in enumerate(VOCAB)}

ROOM_TYPES = ("Kitchen", "LivingRoom", "Bedroom", "Bathroom")

# Targets by room type, verbatim from the released code.
TARGETS_BY_ROOM: dict[str, tuple[str, ...]] = {
    "Kitchen": ("Toaster", "Spatula", "Bread", "Mug", "CoffeeMachine", "Apple"),
    "LivingRoom": ("Painting", "Laptop", "Television", "RemoteControl", "Vase", "ArmChair"),
    "Bedroom": ("Blinds", "DeskLamp", "Pillow", "AlarmClock", "CD"),
    "Bathroom": ("Mirror", "ToiletPaper", "SoapBar", "Towel", "SprayBottle"),
}
TARGETS: tuple[str, ...] = tuple(t for room in ROOM_TYPES for t in TARGETS_BY_ROOM[room])
TARGET_INDEX = {name: i for i, name in enumerate(TARGETS)}
ROOM_OF_TARGET = {t: room for room, ts in TARGETS_BY_ROOM.items() for t in ts}
MAX_TARGETS_PER_ROOM = max(len(ts) for ts in TARGETS_BY_ROOM.values())  # 6

SPLITS: dict[str, tuple[str, ...]] = {
    "18_4": ("Toaster", "Laptop", "Pillow", "ToiletPaper"),
    "14_8": ("Apple", "Toaster", "Television", "Laptop", "AlarmClock", "Pillow", "ToiletPaper", "Mirror"),
    "normal": (),
}

# AI2-THOR 5.0 type names -> the (older) 101-type vocabulary. Types of 5.0 that are not listed and not in
# the vocabulary (Floor, Faucet, DogBed, ...) still occlude but are never detected. Choices:
# - tables: the old vocabulary had one "TableTop" for every free-standing table surface; the 5.0 side
#   table is the bedroom night stand of the old scenes.
# - Stool (kitchen bar stools) is a seat: Chair. TVStand is a low table under the television: TableTop.
# - The holders and the bathtub basin keep their old names; Bottle is the old Glassbottle.
ALIASES: dict[str, str] = {
    "DiningTable": "TableTop",
    "CoffeeTable": "TableTop",
    "TVStand": "TableTop",
    "SideTable": "NightStand",
    "Bottle": "Glassbottle",
    "ShelvingUnit": "Shelf",
    "Stool": "Chair",
    "BathtubBasin": "Bathtub",
    "HandTowelHolder": "TowelHolder",
    "ToiletPaperHanger": "ToiletPaperRoll",
}


def vocab_class(object_type: str) -> int:
    """Vocabulary index of an AI2-THOR 5.0 objectType, or -1 when it is never detected."""
    return VOCAB_INDEX.get(ALIASES.get(object_type, object_type), -1)


# Scenes: FloorPlan 1-30 kitchens, 201-230 living rooms, 301-330 bedrooms, 401-430 bathrooms;
# 1-20 of each room type train, 21-30 test (the paper has no validation split).
ROOM_OFFSET = {"Kitchen": 0, "LivingRoom": 200, "Bedroom": 300, "Bathroom": 400}
ALL_SCENES: tuple[str, ...] = tuple(f"FloorPlan{ROOM_OFFSET[r] + i}" for r in ROOM_TYPES for i in range(1, 31))
TRAIN_SCENES = tuple(s for s in ALL_SCENES if int(s[9:]) % 100 <= 20)
TEST_SCENES = tuple(s for s in ALL_SCENES if int(s[9:]) % 100 > 20)
# Validation (for choosing hyperparameters, never the test scenes): the last five training floorplans of each room
# type, with the split's classes as targets; they stay in training (see docs/training.md, "Validation").
VAL_SCENES = tuple(s for s in TRAIN_SCENES if int(s[9:]) % 100 > 15)
SCENE_SETS = ("test", "val")  # evaluation.scene_pool: val is the last quarter of each room's training scenes


def eval_scene_sets(value: str) -> tuple[str, ...]:
    """The scene sets of an eval_scenes value: one of SCENE_SETS, or several joined by '+' (val+test: a run that is
    chosen on val and reported on test without a second run). Checked by config.validate."""
    return tuple(value.split("+"))


def room_of_scene(scene: str) -> str:
    if scene not in ALL_SCENES:
        raise UserError(f"unknown scene {scene!r}: iTHOR scenes are FloorPlan1-30, 201-230, 301-330, 401-430"
                        + closest(scene, ALL_SCENES))
    n = int(scene[9:])
    return ROOM_TYPES[0] if n < 100 else ROOM_TYPES[n // 100 - 1]


@dataclasses.dataclass(frozen=True)
class Split:
    """Which targets are unseen; unseen classes are removed from the detection vocabulary."""

    name: str
    unseen: tuple[str, ...]

    @property
    def seen(self) -> tuple[str, ...]:
        return tuple(t for t in TARGETS if t not in self.unseen)

    @property
    def rows(self) -> tuple[int, ...]:
        """Vocabulary indices kept in the detection matrix, in vocabulary order."""
        return tuple(i for i, name in enumerate(VOCAB) if name not in self.unseen)

    def group(self, kind: str, room: str) -> tuple[str, ...]:
        pool = self.unseen if kind == "unseen" else self.seen
        return tuple(t for t in TARGETS_BY_ROOM[room] if t in pool)


def parse_split(spec: str) -> Split:
    """'18_4', '14_8', 'normal', or a comma list of unseen target classes ('Toaster,Laptop')."""
    spec = str(spec).strip()
    if spec in SPLITS:
        unseen = SPLITS[spec]
    else:
        names = [s.strip() for s in spec.split(",") if s.strip()]
        if not names:
            raise UserError(f"empty split {spec!r}: use 18_4, 14_8, normal or a comma list of target classes")
        for n in names:
            if n not in TARGET_INDEX:
                if "," not in spec:
                    raise UserError(f"unknown split or class {n!r}: splits are {', '.join(SPLITS)}, classes are the"
                                    f" 22 targets" + closest(n, list(SPLITS) + list(TARGETS)))
                raise UserError(f"unknown target class {n!r} in split {spec!r}" + closest(n, TARGETS))
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise UserError(f"split {spec!r} names {', '.join(repeated)} twice: list each unseen class once")
        unseen = tuple(t for t in TARGETS if t in names)  # canonical order
    split = Split(name=spec, unseen=unseen)
    for room in ROOM_TYPES:
        if not split.group("seen", room):
            raise UserError(f"split {spec!r} leaves room type {room} without seen targets to train on")
    return split
