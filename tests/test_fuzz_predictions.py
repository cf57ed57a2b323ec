"""Predictions files scored against the toy cache: every corruption is a `PredictionError` naming
what is at fault, every valid variant gives the metrics `score` computes from the arrays."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import hostile_pickle
from hypothesis import event, given, settings
from hypothesis import strategies as st

from riskprep.errors import PredictionError
from riskprep.metrics import (
    evaluate_predictions,
    load_eval_set,
    sample_scores,
    score,
)
from riskprep.parquet import read_table
from riskprep.predictions import write_predictions
from riskprep.store.reader import RiskCache

PROTOCOLS = ("vad", "sparsedrive", "uniad")
GHOSTS = [f"ghost-s{k:03d}" for k in range(20)]  # tokens of no cache at all
STRING, TRAJ = pa.string(), pa.list_(pa.float64())  # the default column types of `write`
FUZZ = settings(max_examples=60, deadline=None, derandomize=True)


@pytest.fixture(scope="module")
def world(toy_cache, tmp_path_factory):
    """The val eval set, reference predictions (GT plus fixed noise), their metrics per protocol
    from `score` on the arrays, the train tokens (unknown to val) and a scratch folder."""
    cache = RiskCache(toy_cache)
    es = load_eval_set(cache, "val")
    pred = es.gt + np.random.default_rng(3).normal(0.0, 1.5, es.gt.shape)
    ref = {p: score(es, pred, p) for p in PROTOCOLS}
    assert all(r["CR"]["avg"] > 0 for r in ref.values())  # collisions to get right, not only zeros
    train = load_eval_set(cache, "train").tokens.tolist()
    return {
        "cache": toy_cache,
        "es": es,
        "pred": pred,
        "ref": ref,
        "train": train,
        "dir": tmp_path_factory.mktemp("fuzz"),
    }


def scored_tokens(es, protocol: str) -> list[str]:
    """The tokens the protocol scores, by its own rule (module docstring), not by `scored_rows`."""
    full = es.mask.all(axis=1)
    return [t for t, f in zip(es.tokens.tolist(), full, strict=True) if f or protocol == "uniad"]


def named(message: str, world) -> set[str]:
    """Every token of the cache or `GHOSTS` that ``message`` mentions."""
    universe = world["es"].tokens.tolist() + world["train"] + GHOSTS
    return {t for t in universe if t in message}


def metrics(r: dict) -> tuple:
    return r["n_samples"], r["L2"], r["CR"]


def write(
    world,
    name: str,
    tokens,
    trajs,
    tok_type=STRING,
    traj_type=TRAJ,
    row_group_size=None,
    extra=False,
):
    path = world["dir"] / name
    cols = {"sample_token": pa.array(tokens, tok_type), "traj": pa.array(trajs, traj_type)}
    if extra:
        cols["score"] = pa.array(np.arange(len(tokens), dtype=np.float64))
    pq.write_table(pa.table(cols), path, row_group_size=row_group_size)
    return path


# ------------------------------------------------------------------------------ random corruptions

OPS = ("drop", "duplicate", "unknown", "length", "bad_value", "null_traj", "null_value")


@st.composite
def corrupted(draw):
    """(protocol, operations, rows left out if the protocol skips them, a shuffler, encodings): 0..3
    random corruptions of the reference rows of val, mixed with valid changes."""
    protocol = draw(st.sampled_from(PROTOCOLS))
    ops = draw(
        st.lists(
            st.tuples(st.sampled_from(OPS), st.integers(0, 10**6), st.integers(0, 10**6)),
            max_size=3,
        )
    )
    leave_out = draw(st.sets(st.integers(0, 23)))
    enc = {
        "large_string": draw(st.booleans()),
        "large_list": draw(st.booleans()),
        "dictionary": draw(st.booleans()),
        "row_group_size": draw(st.sampled_from([None, 1, 5])),
        "extra": draw(st.booleans()),
    }
    return protocol, ops, leave_out, draw(st.randoms(use_true_random=False)), enc


def apply(world, protocol, ops, leave_out, rnd):
    """The rows (token, traj list or None) after the operations, shuffled."""
    es, pred = world["es"], world["pred"]
    skipped = set(es.tokens.tolist()) - set(scored_tokens(es, protocol))
    rows = [
        (t, pred[i].reshape(-1).tolist())
        for i, t in enumerate(es.tokens.tolist())
        if not (i in leave_out and t in skipped)
    ]
    for op, a, b in ops:
        i = a % len(rows)
        token, traj = rows[i]
        traj12 = traj if traj is not None and len(traj) == 12 else [0.0] * 12
        if op == "drop":
            rows = [r for r in rows if r[0] != token]
        elif op == "duplicate":
            rows.append((token, traj))
        elif op == "unknown":
            pool = world["train"] + GHOSTS
            rows.append((pool[b % len(pool)], traj12))
        elif op == "length":
            rows[i] = (token, (traj12 * 2)[: b % 24 if b % 24 != 12 else 13])
        elif op == "bad_value":
            rows[i] = (
                token,
                [
                    (math.nan, math.inf, -math.inf, 1e300, -2e5)[b % 5] if j == b % 12 else v
                    for j, v in enumerate(traj12)
                ],
            )
        elif op == "null_traj":
            rows[i] = (token, None)
        elif op == "null_value":
            rows[i] = (token, [None if j == b % 12 else v for j, v in enumerate(traj12)])
    rnd.shuffle(rows)
    return rows


def offenders(world, protocol, rows) -> set[str]:
    """The tokens at fault in ``rows``, by the rules of the module docstring."""
    tokens = [t for t, _ in rows]
    val = set(world["es"].tokens.tolist())
    bad = {t for t in tokens if tokens.count(t) > 1 or t not in val}
    bad |= {
        t
        for t, x in rows
        if x is None or len(x) != 12 or any(v is None or not abs(v) <= 1e5 for v in x)
    }
    return bad | (set(scored_tokens(world["es"], protocol)) - set(tokens))


@pytest.mark.slow
@settings(FUZZ, max_examples=150)
@given(corrupted())
def test_corrupted_tables_name_an_offending_token_and_valid_ones_score_the_reference(world, case):
    protocol, ops, leave_out, rnd, enc = case
    rows = apply(world, protocol, ops, leave_out, rnd)
    path = write(
        world,
        "fuzz.parquet",
        [t for t, _ in rows],
        [x for _, x in rows],
        tok_type=pa.large_string() if enc["large_string"] else pa.string(),
        traj_type=pa.large_list(pa.float64()) if enc["large_list"] else pa.list_(pa.float64()),
        row_group_size=enc["row_group_size"],
        extra=enc["extra"],
    )
    if enc["dictionary"]:
        table = read_table(path)
        table = table.set_column(
            0, "sample_token", table.column("sample_token").dictionary_encode()
        )
        pq.write_table(table, path)
    bad = offenders(world, protocol, rows)
    event("corrupted" if bad else "valid")
    if bad:
        with pytest.raises(PredictionError) as err:
            evaluate_predictions(world["cache"], path, protocol)
        mentioned = named(str(err.value), world)
        assert mentioned and mentioned <= bad, (str(err.value), bad)
    else:
        r = evaluate_predictions(world["cache"], path, protocol)
        assert metrics(r) == metrics(world["ref"][protocol])
        assert r["n_protocol"] == r["n_samples"] and r["n_ignored"] == len(rows) - r["n_samples"]


# how the column is rewritten -> the column the error must name and the type it must show
RETYPES = {
    "traj as strings": (lambda t, x: (t, pa.array([json.dumps(v) for v in x])), "traj", "string"),
    "traj as lists of strings": (
        lambda t, x: (t, pa.array([[str(u) for u in v] for v in x])),
        "traj",
        "list<element: string>",
    ),
    "traj as a list of lists": (
        lambda t, x: (t, pa.array([np.reshape(v, (6, 2)).tolist() for v in x])),
        "traj",
        "list<element: list<element: double>>",
    ),
    "traj as booleans": (
        lambda t, x: (t, pa.array([[u > 0 for u in v] for v in x])),
        "traj",
        "list<element: bool>",
    ),
    "sample_token as ints": (lambda t, x: (pa.array(range(len(t))), x), "sample_token", "int64"),
    "sample_token as bytes": (
        lambda t, x: (pa.array([s.encode() for s in t], pa.binary()), x),
        "sample_token",
        "binary",
    ),
}


@FUZZ
@given(st.sampled_from(sorted(RETYPES)), st.sampled_from(PROTOCOLS), st.integers(1, 24))
def test_a_mistyped_column_is_named_with_its_type(world, kind, protocol, n):
    retype, column, type_name = RETYPES[kind]
    tokens, trajs = (
        world["es"].tokens[:n].tolist(),
        [p.reshape(-1).tolist() for p in world["pred"][:n]],
    )
    tok, traj = retype(tokens, trajs)
    pq.write_table(pa.table({"sample_token": tok, "traj": traj}), world["dir"] / "typed.parquet")
    with pytest.raises(PredictionError, match=re.escape(f"column {column} is {type_name}, not")):
        evaluate_predictions(world["cache"], world["dir"] / "typed.parquet", protocol)


@FUZZ
@given(st.data())
def test_damaged_bytes_give_a_prediction_error_or_a_result(world, data):
    """Truncated files always fail; flipped bytes fail or score (parquet has no checksum by
    default)."""
    path = write_predictions(
        world["dir"] / "clean.parquet",
        dict(zip(world["es"].tokens.tolist(), world["pred"], strict=True)),
    )
    raw = bytearray(path.read_bytes())
    truncate = data.draw(st.booleans())
    if truncate:
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    else:
        for at in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=8)):
            raw[at] ^= data.draw(st.integers(1, 255))
    (world["dir"] / "damaged.parquet").write_bytes(bytes(raw))
    try:
        r = evaluate_predictions(world["cache"], world["dir"] / "damaged.parquet", "vad")
    except PredictionError as exc:
        event("error")
        assert str(exc).startswith(str(world["dir"] / "damaged.parquet"))
    else:
        event("scored")
        assert not truncate and r["n_samples"] == r["n_protocol"]


# -------------------------------------------------------------------------------- explicit cases


def test_files_that_are_not_parquet(world):
    marker = world["dir"] / "unpickled"
    cases = {
        "empty.parquet": b"",
        "random.parquet": np.random.default_rng(1).bytes(4096),
        "pickle.parquet": hostile_pickle(marker),
        "text.parquet": b"sample_token,traj\na,1\n",
    }
    for name, raw in cases.items():
        (world["dir"] / name).write_bytes(raw)
        with pytest.raises(
            PredictionError, match="empty file" if not raw else "not a readable parquet file"
        ):
            evaluate_predictions(world["cache"], world["dir"] / name, "vad")
    assert not marker.exists()
    empty = write(world, "no_rows.parquet", [], [])
    with pytest.raises(PredictionError, match="no rows"):
        evaluate_predictions(world["cache"], empty, "vad")
    pq.write_table(
        pa.table({"token": ["a"], "traj": [[0.0] * 12]}), world["dir"] / "renamed.parquet"
    )
    with pytest.raises(PredictionError, match="missing column.s. sample_token .has token, traj."):
        evaluate_predictions(world["cache"], world["dir"] / "renamed.parquet", "vad")
    nulls = write(world, "null_token.parquet", ["a", None, "b"], [[0.0] * 12] * 3)
    with pytest.raises(PredictionError, match="1 null sample_token.s., rows 1$"):
        evaluate_predictions(world["cache"], nulls, "vad")


def test_vad_accepts_exactly_the_samples_it_scores(world):
    es, pred = world["es"], world["pred"]
    full = es.mask.all(axis=1)
    assert 0 < full.sum() < len(full)  # val holds samples without a complete future
    everything = write_predictions(
        world["dir"] / "all.parquet", dict(zip(es.tokens.tolist(), pred, strict=True))
    )
    only_full = write_predictions(
        world["dir"] / "full.parquet", dict(zip(es.tokens[full].tolist(), pred[full], strict=True))
    )
    for protocol in ("vad", "sparsedrive"):
        a = evaluate_predictions(world["cache"], everything, protocol)
        b = evaluate_predictions(world["cache"], only_full, protocol)
        assert metrics(a) == metrics(b) == metrics(world["ref"][protocol])
        assert a["n_samples"] == b["n_samples"] == b["n_protocol"] == full.sum()
        assert (a["n_ignored"], b["n_ignored"]) == ((~full).sum(), 0)
    short = es.tokens[~full].tolist()
    with pytest.raises(
        PredictionError, match=f"no prediction for {len(short)} of the {len(full)} samples"
    ) as err:
        evaluate_predictions(world["cache"], only_full, "uniad")  # UniAD scores every sample
    assert named(str(err.value), world) == set(short[:5])


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_allow_missing_scores_exactly_the_covered_samples(world, protocol):
    es, pred = world["es"], world["pred"]
    scored = scored_tokens(es, protocol)
    covered = scored[1::2]  # the others have no prediction; this half holds the colliding samples
    path = write_predictions(
        world["dir"] / "some.parquet",
        {t: p for t, p in zip(es.tokens.tolist(), pred, strict=True) if t in covered},
    )
    with pytest.raises(PredictionError) as err:
        evaluate_predictions(world["cache"], path, protocol)
    absent = [t for t in scored if t not in covered]
    assert f"no prediction for {len(absent)} of the {len(scored)} samples" in str(err.value)
    assert named(str(err.value), world) == set(absent[:5]) and f"and {len(absent) - 5} more" in str(
        err.value
    )
    r = evaluate_predictions(world["cache"], path, protocol, allow_missing=True)
    assert (r["n_samples"], r["n_protocol"], r["n_ignored"]) == (len(covered), len(scored), 0)
    # every sample, then restricted to the covered ones
    keep, l2, col = sample_scores(es, pred, protocol)
    sel = np.isin(es.tokens[keep], covered)
    assert r["CR"]["avg"] > 0
    for i, h in enumerate(("1s", "2s", "3s")):
        assert r["L2"][h] == pytest.approx(l2[sel, i].mean(), rel=1e-12)
        assert r["CR"][h] == pytest.approx(100 * col[sel, i].mean(), rel=1e-12, abs=1e-12)


def test_allow_missing_still_needs_one_scored_sample(world):
    es = world["es"]
    short = ~es.mask.all(axis=1)
    path = write_predictions(
        world["dir"] / "unscored.parquet",
        dict(zip(es.tokens[short].tolist(), es.gt[short], strict=True)),
    )
    with pytest.raises(
        PredictionError, match=f"no prediction for any of the {(~short).sum()} samples"
    ):
        evaluate_predictions(world["cache"], path, "vad", allow_missing=True)


def test_cli_prints_one_line_and_exits_1_on_a_bad_file(world, capsys):
    from riskprep.cli import main

    es = world["es"]
    trajs = [p.reshape(-1).tolist() for p in world["pred"]]
    trajs[3][5] = math.nan
    bad = write(world, "nan.parquet", es.tokens.tolist(), trajs)
    args = ["eval-plan", "--cache", world["cache"], "--protocol", "vad", "--split", "val"]
    capsys.readouterr()
    assert main([*args, "--pred", str(bad)]) == 1
    out, err = capsys.readouterr()
    assert out == "" and err.count("\n") == 1
    assert err.startswith("riskprep eval-plan: error: ") and f"NaN or inf: {es.tokens[3]}\n" in err
    full = es.mask.all(axis=1)
    some = write_predictions(
        world["dir"] / "cli_some.parquet",
        dict(zip(es.tokens[full][:4], world["pred"][full][:4], strict=True)),
    )
    assert main([*args, "--pred", str(some), "--allow-missing", "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert (r["n_samples"], r["n_protocol"], r["n_ignored"]) == (4, full.sum(), 0)
    assert main([*args, "--pred", str(some), "--allow-missing"]) == 0
    assert f"n = 4 of {full.sum()} " in capsys.readouterr().out


def test_messages_count_the_offenders_and_list_the_first_five(world):
    es, pred = world["es"], world["pred"]
    tokens, trajs = es.tokens.tolist(), [p.reshape(-1).tolist() for p in pred]
    dup = write(world, "dup.parquet", tokens + tokens[:7], trajs + trajs[:7])
    with pytest.raises(
        PredictionError,
        match=re.escape(
            ": 7 duplicated sample_token(s): "
            + ", ".join(f"{t} (2 rows)" for t in tokens[:5])
            + " and 2 more"
        ),
    ):
        evaluate_predictions(world["cache"], dup, "vad")
    ghosts = write_predictions(
        world["dir"] / "ghosts.parquet",
        {**dict(zip(tokens, pred, strict=True)), **{g: pred[0] for g in GHOSTS}},
    )
    with pytest.raises(
        PredictionError,
        match=re.escape(
            f": 20 prediction(s) for samples not in split 'val': "
            f"{', '.join(GHOSTS[:5])} and 15 more"
        ),
    ):
        evaluate_predictions(world["cache"], ghosts, "uniad")


def test_a_predictions_dict_follows_the_rules_of_a_file(world):
    es, pred = world["es"], world["pred"]
    good = dict(zip(es.tokens.tolist(), pred, strict=True))
    assert metrics(evaluate_predictions(world["cache"], good, "uniad")) == metrics(
        world["ref"]["uniad"]
    )
    flat = {t: p.reshape(-1) for t, p in good.items()}  # (12,) as in a file
    assert metrics(evaluate_predictions(world["cache"], flat, "vad")) == metrics(
        world["ref"]["vad"]
    )
    token = es.tokens[7]
    for value, what in (
        (np.zeros((6, 3)), r"not \(6, 2\) numbers: " + token + r" \(\(6, 3\)\)"),
        ("fast", r"not \(6, 2\) numbers: " + token + r" \(not numbers\)"),
        (np.full((6, 2), np.inf), "NaN or inf: " + token),
    ):
        with pytest.raises(PredictionError, match=what):
            evaluate_predictions(world["cache"], {**good, token: value}, "uniad")
