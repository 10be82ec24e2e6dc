"""Protocol texts for the simulated-bench tests: a few positions on a line pattern, one simulated scene.

The tests write these texts to files (as an operator would) or parse them, so they are built as TOML text
rather than as protocol objects.
"""

import json
import math


def _toml_value(key: str, value) -> str:
    """``value`` as TOML writes it; floats in a form TOML reads back to the same float."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return repr(value)                       # inf, -inf, nan: TOML's own spellings
        text = repr(value)                           # the shortest text that reads back to this float
        if "e" in text:
            mantissa, exponent = text.split("e")
            text = f"{mantissa}e{int(exponent)}"     # 1e-9, as written by hand, rather than repr's 1e-09
        return text
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a TOML basic string: quotes and control codes escaped
    raise TypeError(f"protocol key {key!r}: {type(value).__name__} value {value!r} is not written; "
                    "allowed are bool, int, float and str")


def _table(title: str, keys: dict | None) -> str:
    if not keys:
        return ""
    return f"[{title}]\n" + "".join(f"{k} = {_toml_value(k, v)}\n" for k, v in keys.items())


def protocol_text(name: str, *, positions: int, lines: int = 2, scene: str = "patch", camera: dict | None = None,
                  calibration: dict | None = None, output: dict | None = None) -> str:
    """Protocol text of ``positions`` positions on ``lines`` lines of the simulated ``scene``; ``camera``,
    ``calibration`` and ``output`` add those tables' keys (a table with no keys is left out)."""
    return (f"name = {_toml_value('name', name)}\n"
            f'[scan]\npattern = "lines"\npositions = {positions}\nlines = {lines}\n'
            + _table("camera", camera) + _table("calibration", calibration) + _table("output", output)
            + f"[simulation]\nscene = {_toml_value('scene', scene)}\n")


def tiny_protocol(n: int = 6, *, name: str = "tiny", reference_every: int | None = None) -> str:
    """The window tests' protocol: ``n`` positions of the patch scene, 1 ns sweeps, two retakes a position;
    ``reference_every`` re-calibrates every that many positions."""
    calibration = {"max_retakes": 2}
    if reference_every is not None:
        calibration["reference_every"] = reference_every
    return protocol_text(name, positions=n, camera={"time_range_s": 1e-9}, calibration=calibration,
                         output={"path": f"{name}.h5"})
