"""The one typed way into the orientation estimator VQF (Laidig & Seel 2023, PyPI ``vqf``).

The package's C++ bindings ship ``.pyi`` files but no ``py.typed`` marker, so type checkers treat it as
untyped. riftd reaches it only through this module: ``_Binding`` declares the part of its interface riftd
uses, ``VqfFilter`` runs it in one mode and names the few state edits the tracker makes (by the keys of
VQF's documented state dictionary).

Inputs are C-contiguous float64 (the bindings refuse anything else): gyro in rad/s, accelerometer in
m/s^2, magnetometer in any unit (VQF's magnetometer thresholds are relative). An all-zero accelerometer
or magnetometer row is VQF's documented "no sample" marker. Orientations are (w, x, y, z), sensor -> ENU.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from vqf import VQF

from riftd.tracking.params import BoolArray, FloatArray


class _Binding(Protocol):
    """What riftd uses of ``vqf.VQF``. ``state`` is a fresh dictionary on every read; assigning one
    replaces the whole state."""

    state: dict[str, Any]

    def update(self, gyr: FloatArray, acc: FloatArray, mag: FloatArray = ...) -> None: ...
    def updateBatch(
        self, gyr: FloatArray, acc: FloatArray, mag: FloatArray = ...
    ) -> dict[str, NDArray[Any]]: ...
    def getQuat6D(self) -> FloatArray: ...
    def getQuat9D(self) -> FloatArray: ...
    def getBiasEstimate(self) -> tuple[FloatArray, float]: ...
    def getMagDistDetected(self) -> bool: ...
    def getRestDetected(self) -> bool: ...


def _binding(ts: float, params: Mapping[str, float | bool]) -> _Binding:
    vqf: _Binding = VQF(ts, **params)
    return vqf


@dataclass(frozen=True)
class VqfState:
    """The estimator's whole state at one moment, to roll back to (opaque: only ``VqfFilter.restore``
    reads it)."""

    fields: Mapping[str, object]


@dataclass(frozen=True)
class BatchResult:
    """What ``VqfFilter.step_batch`` gives for N samples."""

    quat: FloatArray  # [N, 4] orientation after each sample (6D or 9D, the filter's mode)
    bias: FloatArray  # [N, 3] gyro bias estimate after each sample, rad/s
    mag_disturbed: BoolArray | None  # [N] magnetic disturbance detected; None in 6D


class VqfFilter:
    """VQF at a fixed sample time ``ts``, 6D (gyro + accelerometer) or 9D (+ magnetometer).

    In 6D the magnetometer arguments are accepted and not passed on, so callers need not branch.
    """

    def __init__(self, ts: float, nine_d: bool, params: Mapping[str, float | bool] | None = None):
        self.ts = float(ts)
        self.nine_d = nine_d
        self._params = dict(params or {})
        self._vqf = _binding(self.ts, self._params)

    def step(self, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> tuple[FloatArray, FloatArray]:
        """One sample ([3] each): the orientation [4] and the gyro bias estimate [3] after it."""
        v = self._vqf
        if self.nine_d:
            v.update(gyr, acc, mag)
            q = v.getQuat9D()
        else:
            v.update(gyr, acc)
            q = v.getQuat6D()
        return q, v.getBiasEstimate()[0]

    def step_batch(self, gyr: FloatArray, acc: FloatArray, mag: FloatArray) -> BatchResult:
        """N samples ([N, 3] each) in one call."""
        if self.nine_d:
            r = self._vqf.updateBatch(gyr, acc, mag)
            return BatchResult(r["quat9D"], r["bias"], r["magDistDetected"])
        r = self._vqf.updateBatch(gyr, acc)
        return BatchResult(r["quat6D"], r["bias"], None)

    def quat(self) -> FloatArray:
        """The orientation [4] after the last sample (6D or 9D, the filter's mode)."""
        return self._vqf.getQuat9D() if self.nine_d else self._vqf.getQuat6D()

    @property
    def mag_disturbed(self) -> bool:
        """VQF's magnetic disturbance detection after the last sample (always False in 6D)."""
        return self.nine_d and bool(self._vqf.getMagDistDetected())

    @property
    def rest(self) -> bool:
        """VQF's rest detection after the last sample (gyro and accelerometer both still)."""
        return bool(self._vqf.getRestDetected())

    def bias(self) -> FloatArray:
        """The gyro bias estimate [3], rad/s (cheaper than ``bias_state``: no state dictionary)."""
        return self._vqf.getBiasEstimate()[0]

    # ---- state --------------------------------------------------------------------------------------
    def snapshot(self) -> VqfState:
        return VqfState(self._vqf.state)

    def restore(self, state: VqfState) -> None:
        self._vqf.state = dict(state.fields)

    def bias_state(self) -> tuple[FloatArray, FloatArray]:
        """The bias estimate [3] and its covariance (``biasP``, [9], row-major 3x3), copies."""
        s = self._vqf.state
        return np.array(s["bias"], dtype=np.float64), np.array(s["biasP"], dtype=np.float64)

    def set_bias_state(self, bias: FloatArray, bias_p: FloatArray) -> None:
        s = self._vqf.state
        s["bias"], s["biasP"] = bias, bias_p
        self._vqf.state = s

    def restart_inclination(self) -> None:
        """Restart the accelerometer low-pass: its averaging start-up makes the next samples define the
        inclination (full correction); heading untouched."""
        s = self._vqf.state
        s["accLpState"] = np.full(np.shape(s["accLpState"]), math.nan)
        self._vqf.state = s

    def rearm_heading(self) -> None:
        """Re-arm VQF's fast initial heading convergence (the magnetometer gain starts at 1 again)."""
        s = self._vqf.state
        s["kMagInit"] = 1.0
        self._vqf.state = s

    def reset(self, quat: FloatArray) -> None:
        """A fresh estimator (same parameters) whose orientation starts at ``quat`` [4]."""
        self._vqf = _binding(self.ts, self._params)
        s = self._vqf.state
        s["gyrQuat"] = quat
        self._vqf.state = s
