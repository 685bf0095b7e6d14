"""What a frame traced, in words: the governor's choice (``GovernorReport.choice``) next to the mode that
was asked, for frame records (``governor.traced``), ``stats.traced``, the demo report and `riftd watch`.

The configured mode is what a client asked; once the governor has stepped down, the frame was traced
with fewer rays (a sparser lattice, a half-resolution grid, smaller rings, another chroma mode), and
a label that says only "full" would hide that.
"""

from __future__ import annotations

from collections.abc import Mapping

#: Render scales that have a name (RenderSettings.scale: display pixels per traced grid pixel and axis).
_SCALE_NAMES = {2: "half resolution", 4: "quarter resolution"}


def _number(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def describe(choice: Mapping[str, object], level: int | None = None) -> str:
    """``choice`` as a person reads it, e.g. "full, one ray per 4x4 block at half resolution, chroma
    off (governor rung 9)"; ``level`` 0 (the configured settings) gives the mode and chroma only (and
    "temporal accumulation" on a rung that accumulates)."""
    mode = str(choice.get("mode", "?"))
    parts = [mode]
    tier_scale = _number(choice.get("tier_scale"))
    if mode in ("adaptive", "foveated") and tier_scale is not None and tier_scale < 1.0:
        parts.append(f"rings at {tier_scale:.2g} of their radii")
    spacing = choice.get("min_spacing")
    scale = choice.get("scale")
    at = (
        f" at {_SCALE_NAMES.get(scale, f'1/{scale} resolution')}"
        if isinstance(scale, int) and scale > 1
        else ""
    )
    if isinstance(spacing, int) and spacing > 1:
        parts.append(f"one ray per {spacing}x{spacing} block{at}")
    elif at:
        parts.append(at.removeprefix(" at "))
    density = _number(choice.get("density"))
    if spacing is None and density is not None and density < 1.0:  # conventional: a smaller eye buffer
        parts.append(f"eye buffer at {density:.2f} density")
    parts.append(f"chroma {choice.get('chroma', '?')}")
    if choice.get("temporal") == "accumulate":
        parts.append("temporal accumulation")
    label = ", ".join(parts)
    return label if not level else f"{label} (governor rung {level})"


def stepped_down(governor: Mapping[str, object] | None) -> bool:
    """Whether a frame's governor state says it rendered below the configured settings."""
    if governor is None:
        return False
    level = governor.get("level")
    return isinstance(level, int) and level > 0
