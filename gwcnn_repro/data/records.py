"""Index entries shared by every dataset: one ``ShapeRecord`` per mesh file."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class ShapeRecord:
    """One shape of a dataset index.

    Attributes:
        path: the mesh file (absolute or relative to the working directory), as a string.
        label: class index, the position of ``class_name`` in the sorted class names.
        class_name: the class, e.g. ``"armadillo"``.
        shape_id: identifier unique within the dataset, e.g. ``"T137"`` or ``"bathtub_0001"``.
        split: ``"train"``, ``"val"`` or ``"test"``.
    """

    path: str
    label: int
    class_name: str
    shape_id: str
    split: str

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {self.split!r}")


def class_index(class_names: Iterable[str]) -> dict[str, int]:
    """Label of each class: its position among the sorted (plain ``sorted``) unique names."""
    return {name: i for i, name in enumerate(sorted(set(class_names)))}


def select(records: Sequence[ShapeRecord], split: str) -> list[ShapeRecord]:
    """The records of one split, in index order."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    return [r for r in records if r.split == split]


def class_names_of(records: Sequence[ShapeRecord]) -> list[str]:
    """The class names, ordered by label (checks that labels and names agree)."""
    by_label: dict[int, str] = {}
    for r in records:
        if by_label.setdefault(r.label, r.class_name) != r.class_name:
            raise ValueError(
                f"label {r.label} names both {by_label[r.label]!r} and {r.class_name!r}"
            )
    return [by_label[k] for k in sorted(by_label)]
