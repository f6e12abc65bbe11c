"""Channel gates: what a channel requires of an expert before a promotion may point it there.

A gate belongs to one channel name on one backbone (``coral channel gate --backbone H --channel
stable ...``) and applies to every task of that channel. Each rule left unset is not checked; the
rules that are set read the expert's newest evaluation on the gate's suite (any suite if none is
named), in this order:

==================  ============================================================================
rule                passes when
==================  ============================================================================
live                the expert is not yanked
same_backbone       the expert, and the evaluation (``details.backbone_hash``), are on the channel's backbone
evaluation          there is an evaluation to read (only when a rule below is set)
min_episodes        the evaluation ran at least N episodes
min_success_rate    its success rate is at least X
min_gain            success rate minus the base's is at least X *and* the interval of that difference
                    at ``confidence`` lies above zero (the base's numbers come from the evaluation's
                    ``details``: ``base_successes``, ``base_episodes`` (else the same episodes),
                    ``base_success_rate``, as ``sim_eval.results.build_payload`` writes them)
signature           ``require_signature``: the promotion carries a valid approval signed for
                    this expert and channel (``manager.signing``)
==================  ============================================================================

The interval is Newcombe's hybrid score interval for a difference of two independent proportions
(Newcombe 1998, method 10: from the two Wilson score intervals), which keeps its coverage at the
small episode counts and the rates near 0 or 1 that robot evaluations have, where the plain Wald
interval does not. Everything here is pure (no database): ``registry.crud.channels`` reads the rows
and the dashboard shows the same reports for its pending candidates.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from statistics import NormalDist
from typing import Any

from manager.errors import CoralError


class GateFailedError(CoralError, ValueError):
    # 409: the request is right; the state it meets (the expert's evaluations, the channel's gate) does not
    # allow it yet. More evaluations, or another gate, and the same request succeeds.
    code = "gate_failed"
    http_status = 409
    default_fix = (
        "Evaluate the expert until it meets the channel's gate (`coral channel gate --backbone H --channel NAME` "
        "shows it), promote it to a channel without that gate (e.g. canary), or, as an admin decision recorded "
        "in the history, `coral channel set` it."
    )


@dataclass(frozen=True)
class GatePolicy:
    suite: str | None = None
    min_episodes: int | None = None
    min_success_rate: float | None = None
    min_gain: float | None = None
    confidence: float = 0.95
    require_signature: bool = False

    @property
    def reads_evaluation(self) -> bool:
        return self.min_episodes is not None or self.min_success_rate is not None or self.min_gain is not None

    @classmethod
    def of(cls, row: Any) -> GatePolicy:
        """From a ``ChannelGate`` row (or None: no gate, every rule unset)."""
        if row is None:
            return cls()
        return cls(
            row.suite, row.min_episodes, row.min_success_rate, row.min_gain, row.confidence, row.require_signature
        )


@dataclass(frozen=True)
class EvaluationView:
    """The parts of an evaluation the gate reads."""

    id: int
    suite: str
    episodes: int
    successes: int
    success_rate: float
    details: Mapping[str, Any]

    @classmethod
    def of(cls, row: Any) -> EvaluationView:
        return cls(
            int(row.id),
            str(row.suite),
            int(row.episodes),
            int(row.successes),
            float(row.success_rate),
            dict(row.details or {}),
        )


@dataclass(frozen=True)
class RuleResult:
    rule: str
    passed: bool
    detail: str

    def to_dict(self) -> dict[str, Any]:
        return {"rule": self.rule, "passed": self.passed, "detail": self.detail}


@dataclass(frozen=True)
class GateReport:
    passed: bool
    backbone_hash: str
    channel: str
    expert_id: int
    evaluation_id: int | None
    rules: list[RuleResult] = field(default_factory=list)

    @property
    def failed(self) -> list[RuleResult]:
        return [r for r in self.rules if not r.passed]

    @property
    def summary(self) -> str:
        if not self.rules:
            return f"channel {self.channel!r} has no gate: any live expert of the backbone may be promoted"
        if self.passed:
            return f"expert {self.expert_id} passes the gate of channel {self.channel!r}: " + "; ".join(
                r.detail for r in self.rules
            )
        return f"expert {self.expert_id} fails the gate of channel {self.channel!r}: " + "; ".join(
            f"{r.rule}: {r.detail}" for r in self.failed
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "backbone_hash": self.backbone_hash,
            "channel": self.channel,
            "expert_id": self.expert_id,
            "evaluation_id": self.evaluation_id,
            "rules": [r.to_dict() for r in self.rules],
            "summary": self.summary,
        }

    def raise_if_failed(self) -> None:
        if not self.passed:
            raise GateFailedError(self.summary, field="expert_id")


# --------------------------------------------------------------------------- statistics
def z_value(confidence: float) -> float:
    """The two-sided normal quantile: 1.96 at 0.95."""
    return NormalDist().inv_cdf(0.5 + confidence / 2)


def wilson_interval(successes: int, n: int, z: float) -> tuple[float, float]:
    """Wilson's score interval of a proportion."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def difference_interval(s1: int, n1: int, s2: int, n2: int, confidence: float = 0.95) -> tuple[float, float]:
    """Newcombe's hybrid score interval of p1 - p2 (p1 = s1/n1: the expert, p2 = s2/n2: the base)."""
    z = z_value(confidence)
    p1, p2 = s1 / n1, s2 / n2
    l1, u1 = wilson_interval(s1, n1, z)
    l2, u2 = wilson_interval(s2, n2, z)
    d = p1 - p2
    return d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)


def _base_numbers(ev: EvaluationView) -> tuple[int, int] | str:
    """(base successes, base episodes) from the evaluation's details, or why they cannot be read."""
    d = ev.details
    successes, episodes, rate = d.get("base_successes"), d.get("base_episodes"), d.get("base_success_rate")
    if episodes is None:
        episodes = ev.episodes  # coral-eval runs the base on the same seeds
    if successes is None and isinstance(rate, (int, float)) and isinstance(episodes, int):
        successes = round(float(rate) * episodes)
    if not isinstance(successes, int) or not isinstance(episodes, int) or isinstance(successes, bool):
        return (
            f"evaluation {ev.id} carries no base numbers (details.base_successes and base_episodes, "
            "or base_success_rate); run it with the base, as `coral-eval run` does"
        )
    if episodes <= 0 or not 0 <= successes <= episodes:
        return f"evaluation {ev.id}'s base numbers are inconsistent ({successes}/{episodes})"
    return successes, episodes


# --------------------------------------------------------------------------- the gate
def evaluate_gate(
    policy: GatePolicy,
    *,
    channel: str,
    channel_backbone: str,
    expert_id: int,
    expert_backbone: str,
    yanked: bool,
    evaluations: Sequence[EvaluationView],
    signed: bool,
) -> GateReport:
    """Check every rule of ``policy``; ``evaluations`` newest first (the first on the suite is read)."""
    rules: list[RuleResult] = [
        RuleResult("live", not yanked, "the expert is yanked" if yanked else "the expert is live"),
    ]
    chosen = next((e for e in evaluations if policy.suite is None or e.suite == policy.suite), None)
    backbone_ok = expert_backbone == channel_backbone
    detail = (
        f"the expert is on backbone {expert_backbone[:12]}…"
        if backbone_ok
        else f"the expert is on backbone {expert_backbone[:12]}…, the channel on {channel_backbone[:12]}…"
    )
    if backbone_ok and policy.reads_evaluation and chosen is not None:
        ran_on = chosen.details.get("backbone_hash")
        if ran_on is None:
            backbone_ok, detail = (
                False,
                f"evaluation {chosen.id} does not say which backbone it ran on (details.backbone_hash)",
            )
        elif str(ran_on).lower() != channel_backbone:
            backbone_ok, detail = (
                False,
                f"evaluation {chosen.id} ran on backbone {str(ran_on)[:12]}…, "
                f"not the channel's {channel_backbone[:12]}…",
            )
        else:
            detail += f" and evaluation {chosen.id} ran on it"
    rules.append(RuleResult("same_backbone", backbone_ok, detail))
    if policy.reads_evaluation:
        where = f"on suite {policy.suite!r}" if policy.suite else "on any suite"
        if chosen is None:
            rules.append(RuleResult("evaluation", False, f"the expert has no evaluation {where}"))
        else:
            rules.append(
                RuleResult(
                    "evaluation",
                    True,
                    f"evaluation {chosen.id} {where}: {chosen.successes}/{chosen.episodes} = {chosen.success_rate:.3f}",
                )
            )
            if policy.min_episodes is not None:
                ok = chosen.episodes >= policy.min_episodes
                rules.append(
                    RuleResult("min_episodes", ok, f"{chosen.episodes} episodes (needs >= {policy.min_episodes})")
                )
            if policy.min_success_rate is not None:
                ok = chosen.success_rate >= policy.min_success_rate
                rules.append(
                    RuleResult(
                        "min_success_rate",
                        ok,
                        f"success rate {chosen.success_rate:.3f} (needs >= {policy.min_success_rate:.3f})",
                    )
                )
            if policy.min_gain is not None:
                rules.append(_gain_rule(policy, chosen))
    if policy.require_signature:
        rules.append(
            RuleResult(
                "signature",
                signed,
                "a valid signed approval is attached"
                if signed
                else "the promotion carries no valid signed approval (pass --key TEAM.key)",
            )
        )
    # "live" and "same_backbone" always hold for a gate with no rules of its own; an empty gate reports no rules.
    explicit = policy.reads_evaluation or policy.require_signature
    shown = rules if explicit or not all(r.passed for r in rules) else []
    return GateReport(
        all(r.passed for r in rules),
        channel_backbone,
        channel,
        expert_id,
        chosen.id if chosen is not None and policy.reads_evaluation else None,
        shown,
    )


def _gain_rule(policy: GatePolicy, ev: EvaluationView) -> RuleResult:
    assert policy.min_gain is not None
    base = _base_numbers(ev)
    if isinstance(base, str):
        return RuleResult("min_gain", False, base)
    bs, bn = base
    gain = ev.success_rate - bs / bn
    lo, hi = difference_interval(ev.successes, ev.episodes, bs, bn, policy.confidence)
    ok = gain >= policy.min_gain and lo > 0
    pct = f"{policy.confidence:.0%}"
    detail = (
        f"gain {gain:+.3f} ({ev.successes}/{ev.episodes} = {ev.success_rate:.3f} vs base {bs}/{bn} = {bs / bn:.3f}), "
        f"{pct} interval [{lo:+.3f}, {hi:+.3f}]"
    )
    if ok:
        return RuleResult("min_gain", True, detail + f" (needs gain >= {policy.min_gain:+.3f}, interval above zero)")
    why = []
    if gain < policy.min_gain:
        why.append(f"gain below {policy.min_gain:+.3f}")
    if lo <= 0:
        why.append("the interval does not exclude zero")
    return RuleResult("min_gain", False, detail + ": " + " and ".join(why))
