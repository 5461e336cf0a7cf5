"""The 13 ShapeNet categories of Choy et al. (3D-R2N2) used by ONet, by name and WordNet synset id."""

from __future__ import annotations

import re

from aonet.errors import AonetError

#: short name -> ShapeNetCore synset id, for the 13 classes of Choy et al.'s renders
SYNSETS: dict[str, str] = {
    "airplane": "02691156",
    "bench": "02828884",
    "cabinet": "02933112",
    "car": "02958343",
    "chair": "03001627",
    "display": "03211117",
    "lamp": "03636649",
    "loudspeaker": "03691459",
    "rifle": "04090263",
    "sofa": "04256520",
    "table": "04379243",
    "telephone": "04401088",
    "vessel": "04530566",
}
#: synset id -> short name
NAMES: dict[str, str] = {synset: name for name, synset in SYNSETS.items()}

_SYNSET_RE = re.compile(r"^\d{8}$")


def resolve_category(name_or_synset: str) -> str:
    """Synset id of a category given by short name ("chair", any case) or by synset id ("03001627").

    Any 8-digit string is taken as a synset id (ShapeNet has more than these 13 classes).

    Raises:
        AonetError: for anything else, listing the known names.
    """
    key = str(name_or_synset).strip()
    if _SYNSET_RE.match(key):
        return key
    synset = SYNSETS.get(key.lower())
    if synset is None:
        raise AonetError(
            f"unknown category {name_or_synset!r}: expected a synset id or one of {', '.join(SYNSETS)}"
        )
    return synset
