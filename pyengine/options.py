"""The transfer options: one definition, one validation.

Every way of running a transfer — the command line (``transfer``, ``sheet``),
a batch manifest line, :class:`pyengine.engine.Engine` — describes *how* the
avatar is put on the person with the same :class:`TransferOptions`. Each
field is declared once in :data:`FIELDS` (name, default, what it accepts,
its help text); the command-line flags, the manifest keys and the checks
are all made from that table, so an option cannot be spelt two ways or
checked differently in two places.

Spelling: ``color`` (American, like the command line has always been),
``color_reference``, ``smoothing``. A bad value raises :class:`UsageError`
(exit 2) naming the option; :meth:`TransferOptions.from_mapping` lets the
caller turn it into its own error (a manifest line number).
"""

from __future__ import annotations

import argparse
import os
from dataclasses import asdict, dataclass, fields

from .errors import UsageError

MODES = ("clone", "reshape")
COLOR_METHODS = ("pca", "mk", "none")
SKIN_REFERENCES = ("global", "local")
COLOR_FACES = ("source", "avatar")
MAX_SMOOTHING = 0.95


@dataclass(frozen=True)
class Field:
    """One option: its name (manifest key, keyword), default, accepted values
    (a tuple of choices, or a type: ``bool``, ``float`` with a range, ``str``
    for a path), the command-line flag and its help text."""

    name: str
    default: object
    kind: object  # tuple of choices | bool | float | str
    help: str
    flag: str
    lo: float | None = None
    hi: float | None = None


FIELDS: tuple[Field, ...] = (
    Field("mode", "clone", MODES, "clone (the avatar's own textures, default) or reshape (the source's texture "
          "on the avatar's shape)", "--mode"),
    Field("color", "pca", COLOR_METHODS, "colour correction of the components toward the reference (Eq. 16): "
          "pca (default), mk (Monge-Kantorovich) or none", "--color"),
    Field("color_reference", None, str, "the colour distribution the components are mapped to: a JSON "
          "mean+covariance or a sample image (default: the bare face's own skin)", "--color-reference"),
    Field("color_face", "source", COLOR_FACES, "the bare face's own colour: source (default: the person's light "
          "in the frame, a change of light, not of hue: a stylised avatar keeps its colours) or avatar (as trained; "
          "the components are corrected toward it either way)", "--color-face"),
    Field("smoothing", 0.7, float, "temporal smoothing of the tracked shape (One Euro filter: this much at rest, "
          "less as the face moves), 0 (off) .. 0.95 (default %(default)s)",
          "--smoothing", lo=0.0, hi=MAX_SMOOTHING),
    Field("forehead", True, bool, "draw the source's forehead band above the avatar's brows (default: on)",
          "--forehead"),
    Field("blend", True, bool, "Eq. 17 blending masks at the components' borders (default: on)",
          "--blend"),
    Field("skin", "global", SKIN_REFERENCES, "the skin the components' colour is matched to: global (the whole "
          "bare face, default) or local (a ring around each component)", "--skin"),
    Field("scaling", True, bool, "Eq. 9's size scaling of the transferred motion (off: alpha = 1, "
          "the Theobald et al. comparison of the paper's Fig. 10; default: on)", "--scaling"),
    Field("occlusion", True, bool, "keep what covers the face (a hand, a microphone) in front of the avatar: "
          "robust fit + occlusion mask from its residual (default: on)", "--occlusion"),
)  # fmt: skip
BY_NAME = {f.name: f for f in FIELDS}


def _check(f: Field, value):
    """``value`` checked against ``f``; returns the normalised value or raises UsageError."""
    if isinstance(f.kind, tuple):
        if value not in f.kind:
            raise UsageError(f"{f.name} must be one of {', '.join(f.kind)}, got {value!r}")
        return value
    if f.kind is bool:
        if not isinstance(value, bool):
            raise UsageError(f"{f.name} must be true or false, got {value!r}")
        return value
    if f.kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not f.lo <= value <= f.hi:
            raise UsageError(f"{f.name} must be a number in [{f.lo:g}, {f.hi:g}], got {value!r}")
        return float(value)
    if f.kind is str:
        if value is None:
            return None
        if not isinstance(value, (str, os.PathLike)) or not os.fspath(value):
            raise UsageError(f"{f.name} must be a non-empty path, got {value!r}")
        return os.fspath(value)
    raise AssertionError(f"unknown option kind {f.kind!r}")


@dataclass(frozen=True)
class TransferOptions:
    """How the avatar is put on the person (see :data:`FIELDS` for each)."""

    mode: str = "clone"
    color: str = "pca"
    color_reference: str | None = None
    color_face: str = "source"
    smoothing: float = 0.7
    forehead: bool = True
    blend: bool = True
    skin: str = "global"
    scaling: bool = True
    occlusion: bool = True

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, _check(BY_NAME[f.name], getattr(self, f.name)))

    # ---- the ways in
    @classmethod
    def from_mapping(cls, d: dict, *, base=None) -> TransferOptions:
        """From a manifest line's (or any JSON object's) option keys; keys
        that are not options are ignored (the caller checks its own keys).
        ``base``: the directory a relative ``color_reference`` is under."""
        kw = {k: d[k] for k in BY_NAME if k in d}
        ref = kw.get("color_reference")
        if base is not None and isinstance(ref, str) and ref and "://" not in ref and not os.path.isabs(ref):
            kw["color_reference"] = os.path.normpath(os.path.join(os.fspath(base), os.path.expanduser(ref)))
        return cls(**kw)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> TransferOptions:
        """From the flags :func:`add_arguments` added."""
        return cls(**{f.name: getattr(args, f.name) for f in FIELDS if hasattr(args, f.name)})

    # ---- the ways out
    def as_dict(self) -> dict:
        return asdict(self)

    def avatar_kwargs(self) -> dict:
        """The keywords of :class:`pyengine.avatar.transfer.Avatar` (the
        colour reference is loaded by the caller: it is a file)."""
        return {
            "mode": self.mode,
            "colour_method": self.color,
            "blend": self.blend,
            "forehead": self.forehead,
            "skin": self.skin,
            "scaling": self.scaling,
            "color_face": self.color_face,
        }


def option_names() -> tuple[str, ...]:
    return tuple(f.name for f in FIELDS)


def add_arguments(parser: argparse.ArgumentParser, only: tuple[str, ...] | None = None) -> None:
    """Add the command-line flags of every option (or of those in ``only``)."""
    for f in FIELDS:
        if only is not None and f.name not in only:
            continue
        if f.kind is bool:  # --forehead / --no-forehead
            parser.add_argument(f.flag, dest=f.name, action=argparse.BooleanOptionalAction, default=f.default,
                                help=f.help)  # fmt: skip
        elif isinstance(f.kind, tuple):
            parser.add_argument(f.flag, dest=f.name, choices=f.kind, default=f.default, help=f.help)
        elif f.kind is float:
            flags = [f.flag] + (["--smooth"] if f.name == "smoothing" else [])  # --smooth: the old spelling
            parser.add_argument(*flags, dest=f.name, type=float, default=f.default, help=f.help)
        else:
            parser.add_argument(f.flag, dest=f.name, default=f.default, metavar="FILE", help=f.help)
