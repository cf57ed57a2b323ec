"""Closed sets (`riskprep.choices`): a record refuses a name outside its `Literal`, naming the
field, the value and the choices; the tuples for argparse are the Literal's own names."""

from __future__ import annotations

import argparse
import typing
from pathlib import Path

import pytest

from riskprep.build import Backend, BuildRequest
from riskprep.cli import COMMANDS as RISKPREP
from riskprep.commands import build_parser
from riskprep.errors import InputError
from riskprep.metrics import PDMS, PROTOCOLS, Protocol
from riskprep.spec import CacheSpec
from riskworld_model.cli import COMMANDS as RISKWORLD
from riskworld_model.config import VISUAL_MODES, RiskWorldConfig, Visual
from riskworld_model.evaluate import EvalRequest
from riskworld_model.model import RISK_FEATURES, VARIANTS, RiskFeatures, Variant


def test_records_refuse_a_name_outside_their_closed_set():
    with pytest.raises(
        InputError, match=r"BuildRequest\.backend must be one of loky, dask, got 'ray'"
    ):
        BuildRequest(Path("s.toml"), None, "v1.0-mini", "out", backend="ray")
    with pytest.raises(
        InputError, match=r"EvalRequest\.variant must be one of full, csr, no_transport, got 'pri'"
    ):
        EvalRequest("cache", "model.pt", variant="pri")
    with pytest.raises(InputError, match=r"EvalRequest\.protocol must be one of vad, sparsedrive"):
        EvalRequest("cache", "model.pt", protocol="stp3")
    with pytest.raises(
        InputError, match=r"RiskWorldConfig\.visual must be one of none, precomputed, camera"
    ):
        RiskWorldConfig.from_spec(CacheSpec(), "tiny", visual="geobev")
    with pytest.raises(InputError, match=r"VisualSource\.mode must be one of none, precomputed"):
        EvalRequest("cache", "model.pt", visual="geobev")
    # every name of the set is accepted
    for backend in ("loky", "dask"):
        assert BuildRequest(Path("s.toml"), None, "v", "out", backend=backend).backend == backend
    for v in VARIANTS:
        for rf in RISK_FEATURES:
            for p in PROTOCOLS:
                assert EvalRequest("c", "m", variant=v, risk_features=rf, protocol=p).variant == v


def _choices(commands: dict, command: str, option: str) -> tuple[str, ...]:
    """The argparse choices of ``option`` of ``command`` in a console script's `COMMANDS`."""
    parser = build_parser("prog", "", commands)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    action = next(a for a in sub.choices[command]._actions if option in a.option_strings)
    return tuple(sorted(action.choices))


def test_the_command_lines_offer_exactly_the_literal_names():
    """The CLIs take their choices from the same Literal the records check, so the two agree."""
    assert tuple(PROTOCOLS) == typing.get_args(Protocol)
    assert _choices(RISKPREP, "build", "--backend") == tuple(sorted(typing.get_args(Backend)))
    # eval-plan also takes the PDM score, which is no L2 / CR protocol (riskworld eval does not)
    assert _choices(RISKPREP, "eval-plan", "--protocol") == tuple(
        sorted((*typing.get_args(Protocol), PDMS, "all"))
    )
    assert _choices(RISKWORLD, "eval", "--variant") == tuple(sorted(typing.get_args(Variant)))
    assert _choices(RISKWORLD, "eval", "--risk-features") == tuple(
        sorted(typing.get_args(RiskFeatures))
    )
    assert _choices(RISKWORLD, "eval", "--protocol") == tuple(sorted(typing.get_args(Protocol)))
    assert VARIANTS == typing.get_args(Variant) and RISK_FEATURES == typing.get_args(RiskFeatures)
    assert VISUAL_MODES == typing.get_args(Visual)
    assert VARIANTS == ("full", "csr", "no_transport")
    assert RISK_FEATURES == ("normal", "zero", "shuffle")
    assert VISUAL_MODES == ("none", "precomputed", "camera")
