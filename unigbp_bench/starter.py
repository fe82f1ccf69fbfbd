"""Commented starter specs, as ``unigbp-bench init [--mode tracking|planning] FILE`` writes them.

Every optional key is listed, commented out, with its default taken from
:data:`unigbp_bench.spec.DEFAULTS` and its meaning from :data:`unigbp_bench.spec.MEANINGS` (both read
from the field metadata of the spec model and the settings classes), so the starter cannot disagree
with the loader: uncommenting a line changes nothing until its value is edited.
"""

from __future__ import annotations

from unigbp_bench.spec import DEFAULTS, MEANINGS, MODES

_HEADER = """\
# A unigbp_bench problem spec, written by `unigbp-bench init --mode {mode}`.
# Every key is explained in the repository's docs/model.md, section 8 (the spec file). Lines left
# commented out take the default they show. Solve this file and draw the result with
#     unigbp-bench solve {file} --plot {stem}.png
# All sigma_* are standard deviations; Q, R, S are precisions (a list is a diagonal).
"""


def _line(code: str, comment: str) -> str:
    return f"{code.ljust(33)} # {comment}"


def _body(mode: str, name: str, dt: float, horizon: int) -> list[str]:
    tracking = mode == "tracking"
    return [
        f'name = "{name}"',
        _line(f'mode = "{mode}"', "follow each robot's reference; or \"planning\"" if tracking else
              "plan a path around the other robots, then track it; or \"tracking\""),
        _line("# collisions = false", "collision factors; default: true in planning mode with 2+ robots")
        if tracking else _line("collisions = true", "the default in planning mode with 2+ robots"),
        "",
        "[time]",
        _line(f"dt = {dt}", "step (s), > 0"),
        _line(f"horizon = {horizon}", "N: steps in one planning window"),
        _line(f"# duration = {round(horizon * dt, 10)}", "closed-loop length (s), studies; default horizon * dt"),
        "",
        "[model]",
        _line('type = "double_integrator"', "x = [px, py, vx, vy], u = [ax, ay]; or \"linear\" with A, B"),
        "",
        "[weights]",
        _line("Q = [10.0, 10.0, 1.0, 1.0]", "tracking precision on [px, py, vx, vy]"),
        _line("R = [1.0, 1.0]", "effort precision on [ax, ay]"),
        _line("# S = [10.0, 10.0, 1.0, 1.0]", "terminal precision at k = N; default Q"),
    ]


_ROBOTS = {
    "tracking": """
# Each robot: a start state [px, py, vx, vy] and a reference to follow:
#   {type = "circle", center = [x, y], radius = r, omega = w, phase = p}   (omega in rad/s, sign = direction)
#   {type = "line", from = [x, y], to = [x, y], duration = T}
#   {type = "state", value = [px, py, vx, vy]}
[[robots]]
start = [3.0, 0.0, 0.0, 0.0]
reference = { type = "circle", center = [0.0, 0.0], radius = 3.0, omega = 0.3, phase = 0.0 }

[[robots]]
start = [-1.0, 1.0, 0.0, 0.0]
reference = { type = "line", from = [-4.0, 1.0], to = [4.0, 1.0], duration = 10.0 }
""",
    "planning": """
# Each robot: a start state [px, py, vx, vy] and a goal position (the plan is seeded by the straight
# line to it), or a reference as in tracking mode. The plan r_k is a variable: GBP bends it around
# the other robots, then tracks it.
[[robots]]
start = [-3.0, 0.1, 0.0, 0.0]
goal = [3.0, 0.1]

[[robots]]
start = [3.0, -0.1, 0.0, 0.0]
goal = [-3.0, -0.1]
""",
}


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def _optional(section: str) -> list[str]:
    """The commented-out lines of one section's optional keys, defaults from ``DEFAULTS``."""
    lines = []
    for key, value in DEFAULTS.items():
        table, _, name = key.partition(".")
        if table != section or name == "S":  # S defaults to Q: written out in the header
            continue
        lines.append(_line(f"# {name} = {_toml(value)}", MEANINGS[key]))
    return lines


def starter_spec(mode: str = "tracking", name: str | None = None, file: str = "my.toml") -> str:
    """The text of a commented starter spec.

    Parameters
    ----------
    mode : {"tracking", "planning"}
        Tracking: two robots following a circle and a line. Planning: two robots swapping sides,
        with collision factors.
    name : str, optional
        The spec's ``name`` (default ``my-<mode>``).
    file : str
        The file name the header's example command uses.

    Returns
    -------
    str
        TOML text that :func:`unigbp_bench.spec.load_spec` accepts.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    dt, horizon = 0.1, 100 if mode == "tracking" else 40
    stem = file[:-5] if file.endswith(".toml") else file
    lines = [_HEADER.format(file=file, stem=stem, mode=mode), *_body(mode, name or f"my-{mode}", dt, horizon),
             *_optional("weights"), "", "[noise]", *_optional("noise"), "",
             _line("[solver]", "GBP settings; the solve command's options override them"), *_optional("solver")]
    return "\n".join(lines) + "\n" + _ROBOTS[mode]
