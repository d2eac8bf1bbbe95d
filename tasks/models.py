"""Loading and saving the run's model checkpoints in its store."""

from __future__ import annotations

import re

from infra.checkpoints import classifier_from_bytes, density_from_bytes, policy_from_bytes, proximity_from_bytes
from infra.corruption import CorruptFileError, move_aside_hint
from tasks.context import RunContext

_ROUND_RE = re.compile(r"-(\d+)\.pt$")


def checkpoint_rounds(ctx: RunContext, kind: str) -> list[tuple[int, str]]:
    out = []
    for key in ctx.store.store.list(f"{ctx.store.base}/checkpoints/"):
        name = key.rsplit("/", 1)[1]
        m = _ROUND_RE.search(name)
        if name.startswith(f"{kind}-") and m:
            out.append((int(m.group(1)), key))
    return sorted(out)


def latest_key(ctx: RunContext, kind: str, upto_round: int | None = None) -> tuple[int, str] | None:
    """The newest checkpoint of ``kind`` up to ``upto_round``: looked up directly when
    that round has one (the usual case: no listing of a folder that grows every round)."""
    if upto_round is not None and upto_round >= 0:
        key = ctx.store.checkpoint_key(kind, upto_round)
        if ctx.store.store.exists(key):
            return upto_round, key
    rounds = [(r, k) for r, k in checkpoint_rounds(ctx, kind) if upto_round is None or r <= upto_round]
    return rounds[-1] if rounds else None


def decode_checkpoint(ctx: RunContext, key: str, decode):
    """``decode(bytes)`` of checkpoint ``key``; undecodable bytes raise a CorruptFileError naming it."""
    data = ctx.store.store.get_bytes(key)
    try:
        return decode(data)
    except Exception as exc:  # torch.load raises UnpicklingError, RuntimeError, EOFError, ... on garbage
        path = ctx.store.path_of(key)
        raise CorruptFileError("checkpoint", path, exc, move_aside_hint(
            path, "the run goes on from the checkpoint before it (a round not completed yet trains it again)")) from None


def load_latest_policy(ctx: RunContext, upto_round: int | None = None, with_checkpoint: bool = False,
                       weights: str = "acting"):
    found = latest_key(ctx, "policy", upto_round)
    if found is None:
        return (None, None) if with_checkpoint else None
    policy, ck = decode_checkpoint(ctx, found[1], lambda b: policy_from_bytes(b, ctx.config.policy, weights=weights))
    return (policy, ck) if with_checkpoint else policy


def load_latest_proximity(ctx: RunContext, upto_round: int | None = None, with_checkpoint: bool = False):
    found = latest_key(ctx, "proximity", upto_round)
    if found is None:
        return (None, None) if with_checkpoint else None
    model, ck = decode_checkpoint(ctx, found[1], proximity_from_bytes)
    return (model, ck) if with_checkpoint else model


def load_latest_classifier(ctx: RunContext, upto_round: int | None = None, with_checkpoint: bool = False):
    found = latest_key(ctx, "classifier", upto_round)
    if found is None:
        return (None, None) if with_checkpoint else None
    model, ck = decode_checkpoint(ctx, found[1], classifier_from_bytes)
    return (model, ck) if with_checkpoint else model


def load_latest_density(ctx: RunContext, upto_round: int | None = None,
                        with_counted: bool = False):
    found = latest_key(ctx, "density", upto_round)
    if found is None:
        return (None, []) if with_counted else None
    density, counted = decode_checkpoint(ctx, found[1], lambda data: density_from_bytes(data, ctx.config.reachability))
    return (density, counted) if with_counted else density
