"""SHREC'11 non-rigid shapes (Lian et al. 2011), the paper's §5.1 benchmark, in two layouts.

- **MeshCNN layout** (``shrec_16/<class>/{train,test}/T<id>.obj``): the folder is the class, and
  split "16" uses the shipped train/test folders.
- **Flat layout** (``<root>/T<id>.off`` plus a Princeton ``.cla`` label file): split "16" draws
  16 train / the rest test per class from a seed.

Split "10" pools each class and draws 10 train / the rest test per class from a seed, in both
layouts. Draws are per class, from a generator seeded by ``(seed, crc32(class name))``, over the
ids in numeric order, so they depend neither on the file system's order nor on the other classes.
"""

from __future__ import annotations

import logging
import re
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gwcnn_repro.data.records import ShapeRecord, class_index
from gwcnn_repro.errors import DatasetError

log = logging.getLogger(__name__)

#: Class names of the Princeton label file that the MeshCNN folders spell differently.
SHREC11_CLASS_ALIASES: dict[str, str] = {"man_test": "man", "snake_test": "snake"}
#: Train shapes per class of each named split (the rest of the class is the test set).
SPLIT_N_TRAIN: dict[str, int] = {"16": 16, "10": 10}
MESH_SUFFIXES = (".obj", ".off", ".ply")


@dataclass(frozen=True)
class ClaFile:
    """A parsed Princeton Shape Benchmark ``.cla`` file.

    Attributes:
        classes: class name -> model ids, both in file order.
        parents: class name -> parent class name (``"0"`` for a root class).
        n_models: the model count declared on line 2.
    """

    classes: dict[str, tuple[int, ...]]
    parents: dict[str, str]
    n_models: int

    def labels(self, aliases: Mapping[str, str] | None = None) -> dict[int, str]:
        """Model id -> class name, with ``aliases`` applied to the names."""
        aliases = aliases or {}
        return {i: aliases.get(c, c) for c, ids in self.classes.items() for i in ids}


def read_cla(path: str | Path) -> ClaFile:
    """Parse a Princeton ``.cla`` label file.

    Format: ``PSB <version>``, then ``<n_classes> <n_models>``, then for each class a line
    ``<name> <parent> <count>`` followed by ``count`` lines of one model id each. Blank lines and
    CRLF line ends are allowed.

    Raises:
        DatasetError: the file is missing, or its header, counts or ids are inconsistent.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read label file ({e.strerror})") from e
    lines = [(n, ln.split()) for n, ln in enumerate(text.splitlines(), start=1) if ln.strip()]
    if len(lines) < 2 or len(lines[0][1]) != 2 or lines[0][1][0] != "PSB":
        raise DatasetError(f"{path}: not a .cla file (line 1 must be 'PSB <version>')")
    n_classes, n_models = _ints(path, *lines[1], count=2)

    classes: dict[str, tuple[int, ...]] = {}
    parents: dict[str, str] = {}
    seen: dict[int, str] = {}
    k = 2
    while k < len(lines):
        lineno, tok = lines[k]
        if len(tok) != 3:
            prev = next(reversed(classes), None)
            hint = f" (class {prev!r} lists more ids than its count)" if prev else ""
            raise DatasetError(f"{path}:{lineno}: expected '<name> <parent> <count>'{hint}")
        name, parent = tok[0], tok[1]
        (count,) = _ints(path, lineno, tok[2:], count=1)
        if name in classes:
            raise DatasetError(f"{path}:{lineno}: class {name!r} appears twice")
        ids = []
        for j in range(count):
            if k + 1 + j >= len(lines) or len(lines[k + 1 + j][1]) != 1:
                raise DatasetError(
                    f"{path}:{lineno}: class {name!r} declares {count} models but lists {j}"
                )
            (mid,) = _ints(path, *lines[k + 1 + j], count=1)
            if mid in seen:
                raise DatasetError(f"{path}: model {mid} is in both {seen[mid]!r} and {name!r}")
            seen[mid] = name
            ids.append(mid)
        classes[name] = tuple(ids)
        parents[name] = parent
        k += 1 + count

    if len(classes) != n_classes:
        raise DatasetError(f"{path}: header declares {n_classes} classes, file has {len(classes)}")
    if len(seen) != n_models:
        raise DatasetError(f"{path}: header declares {n_models} models, classes list {len(seen)}")
    return ClaFile(classes=classes, parents=parents, n_models=n_models)


def _ints(path: Path, lineno: int, tok: list[str], count: int) -> list[int]:
    if len(tok) != count:
        raise DatasetError(f"{path}:{lineno}: expected {count} integer(s), got {' '.join(tok)!r}")
    try:
        vals = [int(t) for t in tok]
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: expected integers, got {' '.join(tok)!r}") from None
    if any(v < 0 for v in vals):
        raise DatasetError(f"{path}:{lineno}: negative value in {' '.join(tok)!r}")
    return vals


def index_shrec(
    root: str | Path,
    split: str | int = "16",
    seed: int = 0,
    layout: str = "auto",
    cla_path: str | Path | None = None,
    class_aliases: Mapping[str, str] | None = None,
) -> list[ShapeRecord]:
    """Index a SHREC'11 folder (no mesh is read).

    Args:
        root: the dataset folder (``.../shrec_16`` for the MeshCNN layout).
        split: ``"16"`` (16 train / 4 test per class) or ``"10"`` (10 / 10); see the module doc.
        seed: seed of the drawn splits (unused for split "16" on the MeshCNN layout).
        layout: ``"meshcnn"``, ``"flat"`` or ``"auto"`` (detect from the folder).
        cla_path: label file of the flat layout; default: the single ``*.cla`` file in ``root``.
        class_aliases: renames of ``.cla`` class names; default ``SHREC11_CLASS_ALIASES``, so
            both layouts give the same class names and labels.

    Returns:
        The records sorted by label, then numeric id. Labels index the sorted class names.

    Raises:
        DatasetError: missing root, unknown split or layout, inconsistent labels or files.
    """
    root = Path(root)
    split = str(split)
    if split not in SPLIT_N_TRAIN:
        raise DatasetError(
            f"unknown SHREC'11 split {split!r}; expected one of {list(SPLIT_N_TRAIN)}"
        )
    if not root.is_dir():
        raise DatasetError(f"{root}: SHREC'11 root folder does not exist")
    if layout == "auto":
        layout = _detect_layout(root)
    if layout == "meshcnn":
        files = _meshcnn_files(root)
    elif layout == "flat":
        aliases = SHREC11_CLASS_ALIASES if class_aliases is None else class_aliases
        files = _flat_files(root, cla_path, aliases)
    else:
        raise DatasetError(f"unknown SHREC'11 layout {layout!r}; expected meshcnn, flat or auto")

    if layout == "flat" or split != "16":
        files = _draw_split(files, SPLIT_N_TRAIN[split], seed)
    labels = class_index(c for c, _, _ in files.values())
    records = [
        ShapeRecord(path=str(p), label=labels[c], class_name=c, shape_id=sid, split=s)
        for sid, (c, s, p) in files.items()
    ]
    records.sort(key=lambda r: (r.label, _id_key(r.shape_id)))
    return records


def _detect_layout(root: Path) -> str:
    subdirs = [d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")]
    if any((d / s).is_dir() for d in subdirs for s in ("train", "test")):
        return "meshcnn"
    if any(p.suffix.lower() in MESH_SUFFIXES for p in root.glob("T*")):
        return "flat"
    raise DatasetError(
        f"{root}: neither a MeshCNN layout (<class>/train|test/) nor a flat one (T<id>.off + .cla)"
    )


def _meshcnn_files(root: Path) -> dict[str, tuple[str, str, Path]]:
    """shape id -> (class, split, path) of ``<root>/<class>/{train,test}/*``."""
    files: dict[str, tuple[str, str, Path]] = {}
    for cdir in sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith(".")):
        splits = [s for s in ("train", "test") if (cdir / s).is_dir()]
        if not splits:
            raise DatasetError(f"{cdir}: class folder without train/ or test/ subfolder")
        n_before = len(files)
        for s in splits:
            for p in sorted((cdir / s).iterdir()):
                if p.suffix.lower() not in MESH_SUFFIXES:
                    continue
                if p.stem in files:
                    raise DatasetError(f"{p}: shape id {p.stem!r} also in {files[p.stem][2]}")
                files[p.stem] = (cdir.name, s, p)
        if len(files) == n_before:
            raise DatasetError(f"{cdir}: class folder holds no mesh file {MESH_SUFFIXES}")
    if not files:
        raise DatasetError(f"{root}: no class folders")
    return files


def _flat_files(
    root: Path, cla_path: str | Path | None, aliases: Mapping[str, str]
) -> dict[str, tuple[str, str, Path]]:
    if cla_path is None:
        found = sorted(root.glob("*.cla"))
        if len(found) != 1:
            raise DatasetError(
                f"{root}: flat layout needs cla_path (found {len(found)} *.cla files in the folder)"
            )
        cla_path = found[0]
    cla = read_cla(cla_path)
    on_disk = {p.stem: p for p in sorted(root.glob("T*")) if p.suffix.lower() in MESH_SUFFIXES}
    files: dict[str, tuple[str, str, Path]] = {}
    missing = []
    for mid, cname in cla.labels(aliases).items():
        sid = f"T{mid}"
        if sid not in on_disk:
            missing.append(sid)
            continue
        files[sid] = (cname, "train", on_disk[sid])  # split drawn later
    if missing:
        shown = ", ".join(sorted(missing, key=_id_key)[:5])
        raise DatasetError(
            f"{root}: {len(missing)} model id(s) of {cla_path} have no mesh file, e.g. {shown}"
        )
    extra = sorted(set(on_disk) - set(files), key=_id_key)
    if extra:
        log.warning("%s: %d mesh file(s) not in %s are ignored, e.g. %s", root, len(extra),
                    cla_path, ", ".join(extra[:5]))
    return files


def _draw_split(
    files: dict[str, tuple[str, str, Path]], n_train: int, seed: int
) -> dict[str, tuple[str, str, Path]]:
    by_class: dict[str, list[str]] = {}
    for sid, (c, _, _) in files.items():
        by_class.setdefault(c, []).append(sid)
    out: dict[str, tuple[str, str, Path]] = {}
    for c, sids in sorted(by_class.items()):
        if len(sids) <= n_train:
            raise DatasetError(
                f"class {c!r} has {len(sids)} shapes; a {n_train}-train split needs more"
            )
        sids.sort(key=_id_key)
        rng = np.random.default_rng([seed, zlib.crc32(c.encode())])
        train = set(rng.permutation(len(sids))[:n_train].tolist())
        for j, sid in enumerate(sids):
            out[sid] = (c, "train" if j in train else "test", files[sid][2])
    return out


def _id_key(shape_id: str) -> tuple[int, str]:
    m = re.search(r"\d+", shape_id)
    return (int(m.group()) if m else -1, shape_id)
