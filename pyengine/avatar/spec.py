"""Avatar specs: what a user writes to name an avatar.

``face=ogre,mouth=goblin,nose=ogre,eyes=joker`` (``eyes`` sets both eyes;
a bare ``ogre`` means every component from ``ogre``; components not named
come from the ``face`` subject; ``face`` not named, or the name ``source``,
means the source person's own model). Names resolve to ``NAME.npz`` in a
subject directory, or are paths to model files.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..aam.landmarks import COMPONENT_NAMES
from ..aam.model import Model, load_model
from ..errors import AvatarSpecError, InputFileError

SPEC_KEYS: tuple[str, ...] = COMPONENT_NAMES + ("eyes",)
SOURCE = "source"  # the avatar-spec name of the source person's own model


def parse_avatar_spec(text: str) -> dict[str, str]:
    """Parse ``face=ogre,mouth=goblin,eyes=joker`` into ``{component: name}``
    for all five components (see the module docstring for the defaults).

    Raises :class:`AvatarSpecError` for an unknown component, an empty name
    or contradicting assignments, listing what exists.
    """
    s = (text or "").strip()
    if not s:
        raise AvatarSpecError("empty avatar spec; write e.g. 'ogre' or 'face=ogre,mouth=goblin,eyes=joker'")
    if "=" not in s and "," not in s:
        return {c: s for c in COMPONENT_NAMES}
    given: dict[str, str] = {}
    for item in s.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise AvatarSpecError(
                f"avatar spec {text!r}: {item!r} is not COMPONENT=NAME (components: {', '.join(SPEC_KEYS)})"
            )
        key, name = (v.strip() for v in item.split("=", 1))
        if key not in SPEC_KEYS:
            raise AvatarSpecError(
                f"avatar spec {text!r}: unknown component {key!r}; components are {', '.join(SPEC_KEYS)}"
            )
        if not name:
            raise AvatarSpecError(f"avatar spec {text!r}: component {key!r} names no subject")
        for c in ("right_eye", "left_eye") if key == "eyes" else (key,):
            if c in given and given[c] != name:
                raise AvatarSpecError(f"avatar spec {text!r}: {c} is given twice ({given[c]!r} and {name!r})")
            given[c] = name
    if not given:
        raise AvatarSpecError(f"avatar spec {text!r} names no component")
    face = given.get("face", SOURCE)
    return {c: given.get(c, face) for c in COMPONENT_NAMES}


def available_subjects(subject_dir) -> list[str]:
    """Names of the model files (``NAME.npz``) in ``subject_dir``."""
    if subject_dir is None or not os.path.isdir(subject_dir):
        return []
    return sorted(p.stem for p in Path(subject_dir).glob("*.npz"))


def resolve_subject(name: str, subject_dir) -> Path:
    """The model file a spec name stands for: an existing path, or
    ``subject_dir/NAME.npz``. Unknown names raise :class:`AvatarSpecError`
    listing the subjects that exist."""
    p = Path(name)
    looks_like_path = p.suffix.lower() == ".npz" or os.sep in name or (os.altsep and os.altsep in name)
    if p.is_file():
        return p
    if looks_like_path:
        raise InputFileError("no such model file", p)
    if subject_dir is not None:
        cand = Path(subject_dir) / f"{name}.npz"
        if cand.is_file():
            return cand
    have = available_subjects(subject_dir)
    where = f" in {subject_dir}" if subject_dir is not None else " (no subject directory given)"
    listing = ", ".join(have) if have else "none"
    raise AvatarSpecError(f"unknown subject {name!r}{where}; subjects: {listing} (or '{SOURCE}', or a model path)")


def load_avatar_models(spec, subject_dir, source: Model | None = None, cache: dict | None = None) -> dict[str, Model]:
    """``{component: Model}`` for a spec (text or parsed dict). ``source``
    stands for the name ``source``; ``cache`` (path → Model) avoids loading a
    subject twice."""
    parts = parse_avatar_spec(spec) if isinstance(spec, str) else dict(spec)
    cache = {} if cache is None else cache
    out: dict[str, Model] = {}
    for c in COMPONENT_NAMES:
        name = parts[c]
        if name == SOURCE:
            if source is None:
                raise AvatarSpecError(f"{c}={SOURCE} needs a source model")
            out[c] = source
            continue
        path = os.path.realpath(resolve_subject(name, subject_dir))
        if path not in cache:
            cache[path] = load_model(path)
        out[c] = cache[path]
    return out


def spec_label(parts: dict[str, str]) -> str:
    """A short human label: ``ogre`` or ``face=ogre,eyes=joker,nose=ogre,mouth=goblin``."""
    names = {Path(v).stem if v.lower().endswith(".npz") else v for v in parts.values()}
    if len(names) == 1:
        return names.pop()

    def short(v):
        return Path(v).stem if v.lower().endswith(".npz") else v

    bits = [f"face={short(parts['face'])}"]
    if parts["right_eye"] == parts["left_eye"]:
        bits.append(f"eyes={short(parts['right_eye'])}")
    else:
        bits += [f"right_eye={short(parts['right_eye'])}", f"left_eye={short(parts['left_eye'])}"]
    bits += [f"nose={short(parts['nose'])}", f"mouth={short(parts['mouth'])}"]
    return ",".join(bits)
