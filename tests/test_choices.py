"""Closed sets (`riskprep.choices`): a record refuses a name outside its `Literal`, naming the
field, the value and the choices; the tuples for argparse are the Literal's own names."""

from __future__ import annotations

import typing
from pathlib import Path

import pytest

from riskprep.build import BuildRequest
from riskprep.errors import InputError
from riskprep.metrics import PROTOCOLS, Protocol
from riskprep.spec import CacheSpec
from riskworld_model.config import VISUAL_MODES, RiskWorldConfig
from riskworld_model.evaluate import EvalRequest
from riskworld_model.model import RISK_FEATURES, VARIANTS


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
        InputError, match=r"RiskWorldConfig\.visual must be one of none, precomputed"
    ):
        RiskWorldConfig.from_spec(CacheSpec(), "tiny", visual="camera")
    # every name of the set is accepted
    for backend in ("loky", "dask"):
        assert BuildRequest(Path("s.toml"), None, "v", "out", backend=backend).backend == backend
    for v in VARIANTS:
        for rf in RISK_FEATURES:
            for p in PROTOCOLS:
                assert EvalRequest("c", "m", variant=v, risk_features=rf, protocol=p).variant == v


def test_the_choice_tuples_are_the_literal_names():
    assert tuple(PROTOCOLS) == typing.get_args(Protocol)
    assert VARIANTS == ("full", "csr", "no_transport")
    assert RISK_FEATURES == ("normal", "zero", "shuffle")
    assert VISUAL_MODES == ("none", "precomputed")
