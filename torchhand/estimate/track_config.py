"""The tracking configuration: everything that defines how :func:`~torchhand.estimate.tracker.track` tracks a
sequence, in one dataclass that the tracker, the evaluation, the calibration from a tracking and the command line
share, with one file form (JSON).

:class:`TrackConfig` holds the ECM settings of every frame (:class:`~torchhand.estimate.em.ECMConfig`), the
initialisation (:class:`~torchhand.estimate.initialization.InitConfig`, for ``init="auto"`` and the
re-initialisation of lost frames), the health thresholds (:class:`~torchhand.estimate.health.HealthConfig`), the
hull-aware fit (``hull_aware`` and :class:`~torchhand.estimate.hull.HullConfig`), the motion prediction
(``velocity``), recovery (``recover``) and digit restarts (``digit_restarts``). What the data are (the voxels,
the start, the cameras' centres) is not part of it: those are :func:`track`'s arguments.

One file form: :meth:`TrackConfig.save` writes ``{"format": "torchhand.track", "version": 1, ...}`` with every
setting (:meth:`TrackConfig.to_dict`); :meth:`TrackConfig.load` reads it back, and also a file that names only
some settings (the rest from ``base``, by default ``TrackConfig()``), e.g. ``{"ecm": {"max_iters": 50},
"recover": true}``. ``torchhand track|calibrate|eval --config TRACK.json`` reads such a file; the flags given on
the command line override it (:meth:`TrackConfig.with_flags`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass, field
from typing import Any

import torch

from torchhand.atomic import atomic_write_text
from torchhand.errors import FileFormatError, TorchhandError
from torchhand.estimate.em import ECMConfig
from torchhand.estimate.health import HealthConfig
from torchhand.estimate.hull import HullConfig
from torchhand.estimate.initialization import InitConfig
from torchhand.solver import DampingPolicy

__all__ = ["TRACK_FORMAT", "TRACK_VERSION", "TrackConfig", "TrackConfigError"]

#: the ``format`` entry of a tracking configuration file (:meth:`TrackConfig.save`)
TRACK_FORMAT = "torchhand.track"
TRACK_VERSION = 1


class TrackConfigError(TorchhandError):
    """A tracking configuration that contradicts itself or holds a value of the wrong kind; the message names
    the setting (``"hull_aware: ..."``, ``"ecm.max_iters: ..."``)."""


@dataclass
class TrackConfig:
    """How a sequence is tracked (:func:`~torchhand.estimate.tracker.track`).

    Attributes:
        ecm: the ECM settings of every frame's fit. Its ``voxel_size`` None: each sequence's voxel size is
            estimated once (:func:`~torchhand.estimate.tracker.sequence_voxel_size`).
        init: the initialisation of ``init="auto"`` and of a lost frame's re-initialisation (``recover``). Its
            ``ecm`` None (the default) means ``ecm`` above, the tracking ECM: the initialisation ends with the
            tracker's own settings (with its ``WIDE_BASIN`` stages first, :meth:`InitConfig.final_config`). An
            ``init.ecm`` given is used as given (a ``voxel_size`` None in it gets the sequence's voxel size too).
        health: the thresholds of the health score (:mod:`torchhand.estimate.health`).
        hull_aware: the voxels are a visual hull: every frame is fitted hull-aware
            (:func:`~torchhand.estimate.hull.fit_hull` with ``hull``), the phantom volume that the start pose's
            own hull predicts left out. Needs the outlier component (``ecm.outliers``) and the cameras' centres
            (``track(..., camera_centers=...)``).
        hull: the settings of the hull-aware fit.
        velocity: start each frame from a constant-velocity prediction of the two previous poses (False: from the
            previous pose, the paper's warm start).
        recover: re-initialise a frame judged lost (its fit ``lost``, quality below
            :data:`~torchhand.estimate.likelihood.LOST_QUALITY`, or its health score below 0).
        digit_restarts: fit every frame from six starts (the prediction and the prediction with one digit reset
            to rest, :func:`~torchhand.estimate.tracker.digit_hypotheses`) and keep the best; six times the work.

    Raises:
        TrackConfigError: a setting of the wrong kind, or ``hull_aware`` without the outlier component.
    """

    ecm: ECMConfig = field(default_factory=ECMConfig)
    init: InitConfig = field(default_factory=InitConfig)
    health: HealthConfig = field(default_factory=HealthConfig)
    hull_aware: bool = False
    hull: HullConfig = field(default_factory=HullConfig)
    velocity: bool = True
    recover: bool = False
    digit_restarts: bool = False

    def __post_init__(self):
        for name, kind in (("ecm", ECMConfig), ("init", InitConfig), ("health", HealthConfig), ("hull", HullConfig)):
            if not isinstance(getattr(self, name), kind):
                got = type(getattr(self, name)).__name__
                raise TrackConfigError(f"{name}: expected {kind.__name__}, got {got}")
        for name in ("hull_aware", "velocity", "recover", "digit_restarts"):
            if not isinstance(getattr(self, name), bool):
                raise TrackConfigError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        if self.init.ecm is not None and not isinstance(self.init.ecm, ECMConfig):
            raise TrackConfigError(f"init.ecm: expected None or an ECMConfig, got {type(self.init.ecm).__name__}")
        if self.hull_aware and not self.ecm.outliers:
            raise TrackConfigError("hull_aware: needs the outlier component (ecm.outliers=True)")

    # ------------------------------------------------------------------------------------------ from flags
    def with_flags(
        self,
        *,
        method: str | None = None,
        outliers: bool | None = None,
        low_lag: bool = False,
        velocity: bool | None = None,
        recover: bool | None = None,
        hull_aware: bool | None = None,
        digit_restarts: bool | None = None,
    ) -> TrackConfig:
        """This configuration with the command line's switches applied (a new one; ``self`` is not changed).

        Each switch given (not None) replaces its setting: ``method`` and ``outliers`` those of ``ecm``,
        ``low_lag=True`` the stop of :meth:`ECMConfig.low_lag` (``stop``, ``step_tol``, ``max_iters``; False leaves
        ``ecm`` as it is), the others the fields of their names.
        """
        ecm = self.ecm
        if low_lag:
            ecm = dataclasses.replace(ecm, **_low_lag_settings())
        ecm_flags = {k: v for k, v in (("method", method), ("outliers", outliers)) if v is not None}
        if ecm_flags:
            try:
                ecm = dataclasses.replace(ecm, **ecm_flags)
            except ValueError as e:
                raise TrackConfigError(f"ecm: {e}") from e
        flags = {"velocity": velocity, "recover": recover, "hull_aware": hull_aware, "digit_restarts": digit_restarts}
        return dataclasses.replace(self, ecm=ecm, **{k: v for k, v in flags.items() if v is not None})

    @classmethod
    def from_flags(cls, **flags) -> TrackConfig:
        """``TrackConfig().with_flags(**flags)``, e.g. ``TrackConfig.from_flags(method="paper", low_lag=True)``."""
        return cls().with_flags(**flags)

    # --------------------------------------------------------------------------------------- what track uses
    def init_config(self, ecm: ECMConfig | None = None) -> InitConfig:
        """The :class:`InitConfig` the tracker initialises with: ``init``, its ``ecm`` None replaced by ``ecm``
        (default: this configuration's ``ecm``). A new object; ``init`` is not changed."""
        if self.init.ecm is not None:
            return self.init
        return dataclasses.replace(self.init, ecm=self.ecm if ecm is None else ecm)

    # ------------------------------------------------------------------------------------------- file form
    def to_dict(self) -> dict[str, Any]:
        """Every setting as plain JSON values (nested dicts per section, lists for tuples); :meth:`from_dict`
        reads it back to an equal configuration. A per-sequence ``ecm.voxel_size`` tensor has no such form
        (a :class:`TrackConfigError`)."""
        return _plain(self, "")

    @classmethod
    def from_dict(cls, data: dict[str, Any], base: TrackConfig | None = None) -> TrackConfig:
        """The configuration of ``data`` (:meth:`to_dict`'s form; the entries ``format`` and ``version`` of a
        file are allowed): the settings it names, the others those of ``base`` (default ``TrackConfig()``). A
        section given in part (``{"ecm": {"max_iters": 50}}``) keeps ``base``'s other settings of it.

        Raises:
            TrackConfigError: an unknown setting, a value of the wrong kind, or one its class rejects; the
            message names the setting (``"ecm.max_iters: ..."``).
        """
        if not isinstance(data, dict):
            raise TrackConfigError(f"track config: expected a JSON object, got {type(data).__name__}")
        data = dict(data)
        fmt = data.pop("format", TRACK_FORMAT)
        if fmt != TRACK_FORMAT:
            raise TrackConfigError(f"format: expected {TRACK_FORMAT!r}, got {fmt!r}")
        version = data.pop("version", TRACK_VERSION)
        if version != TRACK_VERSION:
            raise TrackConfigError(f"version: expected {TRACK_VERSION}, got {version!r}")
        return _merge(cls() if base is None else base, data, "")

    def save(self, path: str | os.PathLike) -> None:
        """Write the configuration as JSON (atomically): ``format``, ``version`` and :meth:`to_dict`."""
        text = json.dumps({"format": TRACK_FORMAT, "version": TRACK_VERSION, **self.to_dict()}, indent=2)
        atomic_write_text(path, text + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike, base: TrackConfig | None = None) -> TrackConfig:
        """Read a file of :meth:`save` (or one naming only some settings, the rest from ``base``, see
        :meth:`from_dict`).

        Raises:
            FileFormatError: the file is not JSON, or a setting is unknown or wrong (the message names the file
            and the setting). OSError: the file cannot be read.
        """
        where = os.fspath(path)
        with open(path, encoding="utf-8") as f:
            text = f.read()
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise FileFormatError(f"track config {where!r}: not JSON ({e})") from e
        try:
            return cls.from_dict(data, base)
        except TrackConfigError as e:
            raise FileFormatError(f"track config {where!r}: {e}") from e


def _low_lag_settings() -> dict[str, Any]:
    """The settings in which :meth:`ECMConfig.low_lag` differs from ``ECMConfig()``."""
    low, default = ECMConfig.low_lag(), ECMConfig()
    return {
        f.name: getattr(low, f.name)
        for f in dataclasses.fields(ECMConfig)
        if getattr(low, f.name) != getattr(default, f.name)
    }


#: the classes a section of the file form can be, by their name in the fields' annotations
_SECTIONS = {c.__name__: c for c in (TrackConfig, ECMConfig, InitConfig, HealthConfig, HullConfig, DampingPolicy)}


def _name(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _plain(value: Any, where: str) -> Any:
    """``value`` as JSON values: a dataclass as a dict of its fields, a tuple as a list, a 0-dim tensor a float."""
    if dataclasses.is_dataclass(value):
        return {f.name: _plain(getattr(value, f.name), _name(where, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple | list):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, torch.Tensor):
        if value.dim() == 0:
            return float(value)
        raise TrackConfigError(
            f"{where}: a tensor of shape {tuple(value.shape)} has no file form (give a number, or None)"
        )
    return value


def _merge(obj: Any, data: Any, where: str) -> Any:
    """The dataclass ``obj`` with the entries of the dict ``data`` in place of its fields (checked by kind)."""
    if not isinstance(data, dict):
        raise TrackConfigError(f"{where or 'track config'}: expected a JSON object, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in data.items():
        name = _name(where, str(key))
        if key not in fields:
            raise TrackConfigError(f"{name}: unknown setting (expected one of {', '.join(fields)})")
        changes[key] = _value(getattr(obj, key), value, fields[key].type, name)
    try:
        return dataclasses.replace(obj, **changes)
    except TrackConfigError:
        raise
    except (ValueError, TypeError) as e:
        raise TrackConfigError(f"{where or 'track config'}: {e}") from e


def _value(current: Any, value: Any, annotation: str, name: str) -> Any:
    """The JSON ``value`` of a field annotated ``annotation`` (e.g. ``"float | None"``, ``"tuple[float, ...]"``,
    ``"ECMConfig"``), converted (a list to a tuple, an int to a float, a dict merged into ``current``)."""
    options = [o.strip() for o in annotation.split("|")]
    if value is None:
        if "None" in options:
            return None
    else:
        for opt in options:
            section = _SECTIONS.get(opt)
            if section is not None and isinstance(value, dict):
                return _merge(current if isinstance(current, section) else section(), value, name)
            if opt == "bool" and isinstance(value, bool):
                return value
            if isinstance(value, bool):
                continue  # True is an int to Python, not to a setting
            if opt == "int" and isinstance(value, int):
                return value
            if opt == "float" and isinstance(value, int | float):
                return float(value)
            if opt == "str" and isinstance(value, str):
                return value
            if opt.startswith("tuple[") and isinstance(value, list):
                item = opt[len("tuple[") : -1].split(",")[0].strip()
                return tuple(_value(None, v, item, f"{name}[{i}]") for i, v in enumerate(value))
    kinds = " or ".join("an object" if o in _SECTIONS else o for o in options if o != "torch.Tensor")
    raise TrackConfigError(f"{name}: expected {kinds}, got {json.dumps(value)}")
