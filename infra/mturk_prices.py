"""MTurk's prices, as its price list states them, and the money values a requester gives.

Per assignment MTurk charges the reward plus its fees:

* a commission of 20% of the reward, 40% for a HIT with 10 or more assignments
  (``MaxAssignments`` >= 10), at least $0.01 an assignment;
* with the Masters qualification required, 5% of the reward more;

each fee rounded to the cent half up (MTurk's rule: $0.104 -> $0.10, $0.105 -> $0.11),
per assignment, because MTurk charges each assignment when it is approved. A HIT commits
``MaxAssignments`` times that when it is created. Example: a reward of $0.50 with
Masters on a HIT of 10 assignments costs $0.50 + $0.20 + $0.03 (5% of $0.50 is $0.025,
rounded up) = $0.73 an assignment, $7.30 the HIT (the unrounded figure is $7.25).

Pure functions over ``Decimal``: no IO.
"""

from __future__ import annotations

import re
from decimal import ROUND_HALF_UP, Decimal, InvalidOperation

CENT = Decimal("0.01")
COMMISSION = Decimal("0.20")
LARGE_HIT_COMMISSION = Decimal("0.40")
LARGE_HIT_ASSIGNMENTS = 10
MASTERS_FEE = Decimal("0.05")
MIN_COMMISSION = Decimal("0.01")

_AMOUNT = re.compile(r"^\+?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
MAX_AMOUNT = Decimal("1000000000")  # a billion dollars: past any real reward or budget
_ACCEPTED_REWARD = "a number of dollars above 0 in whole cents, e.g. '0.50' (sent to MTurk as '0.50')"
_ACCEPTED_BUDGET = "a finite number of dollars above 0, e.g. '6.00'"


def _cents(value: Decimal) -> Decimal:
    return value.quantize(CENT, rounding=ROUND_HALF_UP)


def commission_rate(max_assignments: int) -> Decimal:
    """MTurk's commission: 20%, or 40% on a HIT with 10 or more assignments."""
    return LARGE_HIT_COMMISSION if max_assignments >= LARGE_HIT_ASSIGNMENTS else COMMISSION


def fee_per_assignment(reward: str | Decimal, max_assignments: int, masters: bool) -> Decimal:
    """MTurk's fees on one assignment of a HIT with ``max_assignments``: the commission
    (at least $0.01) plus, with Masters, 5% of the reward; each rounded to the cent."""
    reward = Decimal(reward)
    fee = max(MIN_COMMISSION, _cents(reward * commission_rate(max_assignments)))
    if masters:
        fee += _cents(reward * MASTERS_FEE)
    return fee


def assignment_cost(reward: str | Decimal, max_assignments: int, masters: bool) -> Decimal:
    """What one approved assignment costs: reward plus MTurk's fees."""
    return Decimal(reward) + fee_per_assignment(reward, max_assignments, masters)


def hit_cost(reward: str | Decimal, max_assignments: int, masters: bool) -> Decimal:
    """What creating a HIT commits: ``max_assignments`` assignments at their full cost."""
    return assignment_cost(reward, max_assignments, masters) * max_assignments


def fee_terms(max_assignments: int, masters: bool) -> str:
    """The fee rule that applies, in words: '40% commission for 10+ assignments (at least
    $0.01) + 5% Masters'."""
    rate = commission_rate(max_assignments)
    text = f"{rate * 100:.0f}% commission" + (f" for {LARGE_HIT_ASSIGNMENTS}+ assignments" if rate != COMMISSION else "")
    text += f" (at least ${MIN_COMMISSION})"
    return text + (f" + {MASTERS_FEE * 100:.0f}% Masters" if masters else "")


def fee_rule_text() -> str:
    """MTurk's whole fee rule, in words (help texts, README)."""
    return (f"MTurk's fees: {COMMISSION * 100:.0f}% commission, {LARGE_HIT_COMMISSION * 100:.0f}% on HITs of "
            f"{LARGE_HIT_ASSIGNMENTS}+ assignments, at least ${MIN_COMMISSION} an assignment, "
            f"+{MASTERS_FEE * 100:.0f}% with Masters")


def _amount(text: object) -> Decimal | None:
    if isinstance(text, bool) or not isinstance(text, (str, int, float, Decimal)):
        return None
    shown = str(text).strip()
    if not _AMOUNT.match(shown):
        return None
    try:
        value = Decimal(shown)
    except InvalidOperation:
        return None
    return value if value.is_finite() and abs(value) < MAX_AMOUNT else None


def parse_reward(text: object, name: str = "reward") -> str:
    """A reward as MTurk's Reward wants it: dollars with exactly two decimals ('0.5',
    '5E-1', ' 0.50', '0.500' -> '0.50'). Zero, negative, nan, inf, sub-cent amounts
    (0.005, 0.505) and anything else raise ValueError naming the value."""
    value = _amount(text)
    if value is None or value <= 0 or value != value.quantize(CENT):
        raise ValueError(f"{name} {text!r} is not accepted: give {_ACCEPTED_REWARD}")
    return f"{value.quantize(CENT)}"


def parse_budget(text: object, name: str = "budget_usd") -> Decimal:
    """A budget cap: a finite number of dollars above 0 (nan, inf, 0, negative and
    anything that is not a number raise ValueError naming the value)."""
    value = _amount(text)
    if value is None or value <= 0:
        raise ValueError(f"{name} {text!r} is not accepted: give {_ACCEPTED_BUDGET}")
    return value
