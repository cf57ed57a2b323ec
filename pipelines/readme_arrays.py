"""The "Arrays per sample" table of docs/cache.md (array | shape | dtype | content) from
`riskprep.schema`.

Every row comes from `riskprep.schema.sample_arrays`: the name, the stored dtype and its
dequantization factor, the ``doc`` as the content, and the shape in symbols (H, W, T_h, T, ...).
The schema computes shapes from a spec, so the symbols are found by calling it on a stand-in spec
whose sizes are distinct sentinel numbers (1100 for H, 1200 for W, ...) and mapping the numbers it
returns back to symbols (``T + 1`` -> ``T+1``); the result is checked against the real shapes of
``cache_specs/nuscenes_drf.toml``, whose values the legend lists. The feature orders below the
table are the schema's tuples.

    python pipelines/readme_arrays.py                          # print the block
    python pipelines/readme_arrays.py --write docs/cache.md    # replace it in the page
    python pipelines/readme_arrays.py --check docs/cache.md    # exit 1 when the page differs

The block sits between ``<!-- arrays-table:begin -->`` and ``<!-- arrays-table:end -->``;
``tests/test_readme_tables.py`` fails when it differs from the schema.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from fractions import Fraction
from types import SimpleNamespace

from readme_tables import ROOT, add_block_options, emit

BLOCK = "arrays-table"
PAGE = "docs/cache.md"
"""The page holding the block."""
COMMAND = f"python pipelines/readme_arrays.py --write {PAGE}"
SPEC = ROOT / "cache_specs" / "nuscenes_drf.toml"
"""The spec whose sizes the legend lists (the paper defaults)."""

SYMBOLS: dict[str, tuple[int, str]] = {
    "H": (1100, "grid rows"),
    "W": (1200, "grid columns"),
    "T_h": (1300, "history keyframes, the current one included"),
    "T": (1400, "future keyframes"),
    "C": (1500, "DRF channels (`channels.risk`)"),
    "C_f": (1600, "future DRF channels (`channels.risk_future`)"),
    "M": (1700, "map layers (`channels.map`)"),
    "K": (1800, "candidates"),
    "A": (1900, "actor slots (`actors.max_actors`)"),
    "B": (2000, "object slots (`actors.max_boxes`)"),
}
"""Symbol -> (sentinel size of the stand-in spec, meaning)."""
_MAX_OFFSET = 10
"""A dimension within this of a sentinel is written ``symbol+offset`` / ``symbol-offset``."""


def _stand_in_spec(sizes: dict[str, int]) -> SimpleNamespace:
    """An object with the attributes `sample_arrays` reads, sized by ``sizes`` (symbol -> int)."""
    return SimpleNamespace(
        grid=SimpleNamespace(height=sizes["H"], width=sizes["W"]),
        time=SimpleNamespace(history=sizes["T_h"], future=sizes["T"]),
        channels=SimpleNamespace(
            risk=("",) * sizes["C"], risk_future=("",) * sizes["C_f"], map=("",) * sizes["M"]
        ),
        candidates=SimpleNamespace(count=sizes["K"]),
        actors=SimpleNamespace(max_actors=sizes["A"], max_boxes=sizes["B"]),
    )


def spec_sizes(spec) -> dict[str, int]:
    """The value of every symbol in a resolved spec."""
    return {
        "H": spec.grid.height,
        "W": spec.grid.width,
        "T_h": spec.time.history,
        "T": spec.time.future,
        "C": len(spec.channels.risk),
        "C_f": len(spec.channels.risk_future),
        "M": len(spec.channels.map),
        "K": spec.candidates.count,
        "A": spec.actors.max_actors,
        "B": spec.actors.max_boxes,
    }


def _symbol(dim: int, name: str) -> str:
    for sym, (sentinel, _) in SYMBOLS.items():
        offset = dim - sentinel
        if offset == 0:
            return sym
        if abs(offset) <= _MAX_OFFSET:
            return f"{sym}{offset:+d}"
    if dim >= min(s for s, _ in SYMBOLS.values()) - _MAX_OFFSET:
        raise ValueError(f"{name}: dimension {dim} is no symbol of {sorted(SYMBOLS)}")
    return str(dim)


def _evaluate(dim: str, sizes: dict[str, int]) -> int:
    for sym in sorted(SYMBOLS, key=len, reverse=True):
        if dim == sym:
            return sizes[sym]
        if dim.startswith(sym) and dim[len(sym)] in "+-" and dim[len(sym) + 1 :].isdigit():
            return sizes[sym] + int(dim[len(sym) :])
    return int(dim)


def symbolic_shapes() -> dict[str, tuple[str, ...]]:
    """Array name -> shape in symbols, checked against the real shapes of `SPEC`."""
    from riskprep.schema import sample_arrays
    from riskprep.spec import load_spec

    stand_in = _stand_in_spec({s: v for s, (v, _) in SYMBOLS.items()})
    shapes = {
        name: tuple(_symbol(d, name) for d in a.shape)
        for name, a in sample_arrays(stand_in).items()
    }
    spec = load_spec(SPEC)
    sizes = spec_sizes(spec)
    real = {name: a.shape for name, a in sample_arrays(spec).items()}
    evaluated = {n: tuple(_evaluate(d, sizes) for d in s) for n, s in shapes.items()}
    if evaluated != real:
        bad = next(n for n in real if evaluated.get(n) != real[n])
        raise ValueError(f"{bad}: symbolic shape {shapes.get(bad)} gives {evaluated.get(bad)}")
    return shapes


def _shape(dims: tuple[str, ...]) -> str:
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def _dtype(dtype: str, scale: float | None) -> str:
    if scale is None:
        return dtype
    q = Fraction(scale).limit_denominator(1 << 16)
    factor = f"1/{q.denominator}" if q.numerator == 1 and float(q) == scale else f"{scale:g}"
    return f"{dtype}, x{factor}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def arrays_block() -> str:
    """The page's block: a generated-by comment, the table, the symbols, the feature orders."""
    from riskprep import schema
    from riskprep.spec import load_spec

    shapes = symbolic_shapes()
    sizes = spec_sizes(load_spec(SPEC))
    lines = [
        f"<!-- generated from riskprep/schema.py by: {COMMAND} -->",
        "",
        "| array | shape | dtype | content |",
        "|---|---|---|---|",
    ]
    arrays = schema.sample_arrays(load_spec(SPEC))
    for name, a in arrays.items():
        lines.append(
            f"| `{name}` | {_shape(shapes[name])} | {_dtype(a.dtype, a.scale)} | {_cell(a.doc)} |"
        )
    legend = "; ".join(f"{s} = {sizes[s]} {meaning}" for s, (_, meaning) in SYMBOLS.items())
    notes = f"Sizes in `{SPEC.relative_to(ROOT).as_posix()}` (the paper defaults): {legend}."
    if any(a.scale is not None for a in arrays.values()):
        notes += " `x1/255`: stored value times 1/255 = float value (`QUANTIZED`)."
    features = ("EGO_FEATURES", "ACTOR_FEATURES", "BOX_FEATURES", "COMMANDS")
    notes += " Feature orders: " + "; ".join(
        f"`{n}` = {', '.join(getattr(schema, n))}" for n in features
    )
    wrap = textwrap.TextWrapper(100, break_long_words=False, break_on_hyphens=False)
    lines += ["", *wrap.wrap(notes + ".")]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add_block_options(p, BLOCK, "the schema")
    return emit(p.parse_args(argv), BLOCK, arrays_block(), COMMAND, "readme_arrays")


if __name__ == "__main__":
    sys.exit(main())
