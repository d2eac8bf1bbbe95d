"""MTurk's prices and money values, with MTurk's own numbers: 20% commission, 40% on a
HIT of 10 or more assignments, at least $0.01 an assignment, 5% more with Masters, each
fee rounded to the cent half up; the budget checked before the batch and before each
CreateHIT; Reward and budget values parsed or refused at start-up. The client is the
unchanged boto3 client against the local MTurk server, which keeps its own accounts by
its own copy of the price list."""

from __future__ import annotations

import json
from dataclasses import replace
from decimal import Decimal

import numpy as np
import pytest

from gear_testing.mturk_server import LocalMTurkServer, mturk_client
from gear_testing.s3_server import s3_store
from gear_testing.simulated_workers import StoreEyes, make_workforce, work_all
from infra.mturk_client import ENV_VARS, BudgetExceeded, MTurkConfig, MTurkRequester, mturk_config_from_environment
from infra.mturk_prices import assignment_cost, fee_per_assignment, hit_cost, parse_budget, parse_reward
from infra.shards import RunStore
from tests.test_mturk import ENV, make_pairs


@pytest.mark.parametrize("reward,assignments,masters,fee", [
    ("0.50", 1, False, "0.10"),   # 20% commission
    ("0.50", 9, False, "0.10"),   # 9 assignments: still 20%
    ("0.50", 10, False, "0.20"),  # 10 or more: 40%
    ("0.50", 1, True, "0.13"),    # + Masters: 5% of $0.50 is $0.025, rounded half up to $0.03
    ("0.50", 10, True, "0.23"),   # 40% + 5%
    ("1.00", 10, True, "0.45"),
    ("0.10", 1, True, "0.03"),    # $0.02 + $0.005 -> $0.01
    ("0.30", 1, True, "0.08"),    # $0.06 + $0.015 -> $0.02
    ("0.52", 1, False, "0.10"),   # $0.104 rounds down (MTurk's example)
    ("0.53", 1, False, "0.11"),   # $0.106 rounds up
    ("0.01", 1, False, "0.01"),   # the minimum: 20% of $0.01 is $0.002
    ("0.02", 1, False, "0.01"),   # $0.004 -> $0.00, lifted to the $0.01 minimum
    ("0.01", 1, True, "0.01"),    # the minimum, and Masters' $0.0005 rounds to nothing
    ("0.05", 1, False, "0.01"),   # exactly the minimum
])
def test_fee_per_assignment_follows_the_price_list(reward, assignments, masters, fee):
    assert fee_per_assignment(reward, assignments, masters) == Decimal(fee)
    assert assignment_cost(reward, assignments, masters) == Decimal(reward) + Decimal(fee)
    assert hit_cost(reward, assignments, masters) == (Decimal(reward) + Decimal(fee)) * assignments


def test_default_hit_costs_and_the_budget_help_text():
    cfg = MTurkConfig()  # $0.50, 1 assignment, Masters on
    assert (cfg.reward, cfg.assignments_per_hit, cfg.use_masters) == ("0.50", 1, True)
    assert cfg.cost_per_hit == Decimal("0.63")
    assert replace(cfg, use_masters=False).cost_per_hit == Decimal("0.60")
    assert replace(cfg, assignments_per_hit=10).cost_per_hit == Decimal("7.30")
    assert replace(cfg, assignments_per_hit=10, use_masters=False).cost_per_hit == Decimal("7.00")
    text = ENV_VARS["GEAR_MTURK_BUDGET_USD"]
    assert "20% commission, 40% on HITs of 10+ assignments, at least $0.01 an assignment, +5% with Masters" in text
    assert "20% fee" not in text


def test_the_issue_batch_is_refused_by_its_6_dollar_budget(s3_endpoint):
    """GEAR_MTURK_ASSIGNMENTS=10, GEAR_MTURK_BUDGET_USD=6.00 and today's reward ($0.50,
    Masters on): a HIT of 10 assignments costs 10 x ($0.50 + $0.20 commission at 40% +
    $0.03 Masters) = $7.30 (the issue's $7.25 is 10 x $0.50 x 1.45 before MTurk rounds each
    assignment's $0.225 fee to $0.23). The old 20% rule made it $6.00 and let it through."""
    cfg = mturk_config_from_environment({"GEAR_MTURK_ASSIGNMENTS": "10", "GEAR_MTURK_BUDGET_USD": "6.00"})
    assert (cfg.reward, cfg.use_masters, cfg.budget_usd) == ("0.50", True, 6.0)
    assert Decimal(cfg.reward) * 10 * Decimal("1.20") == Decimal("6.00")  # what the 20% rule charged
    with LocalMTurkServer() as server:
        store = s3_store(s3_endpoint)
        run = RunStore(store, "issue-case")
        requester = MTurkRequester(mturk_client(server.url), ENV, cfg, store)
        with pytest.raises(BudgetExceeded) as refused:
            requester.launch_batch(run, "req-0", make_pairs(8), np.random.default_rng(0))
        assert str(refused.value) == (
            "1 HIT of 10 assignments costs $7.30 ($0.50 reward + $0.23 MTurk fee an assignment: 40% commission for "
            "10+ assignments (at least $0.01) + 5% Masters); with $0.00 committed already that passes the budget "
            "cap of $6.00 (GEAR_MTURK_BUDGET_USD)")
        assert server.backend.hits == {} and requester.created_hits(run) == []
        assert "CreateHIT" not in server.backend.calls

        # with $7.30 it goes through; MTurk's own accounts (the server's copy of the price
        # list) commit the same $7.30, and ten approved assignments spend it
        rich = MTurkRequester(mturk_client(server.url), ENV, replace(cfg, budget_usd=7.30), store)
        (hit_id,) = rich.launch_batch(run, "req-0", make_pairs(8), np.random.default_rng(0))
        assert Decimal(server.backend.balance) == Decimal("10000") - Decimal("7.30")
        [record] = rich.created_hits(run)
        assert (record["reward"], record["max_assignments"], record["masters"], record["cost_usd"]) == \
            ("0.50", 10, True, "7.30")
        rng = np.random.default_rng(0)
        work_all(server.backend, make_workforce(ENV, StoreEyes(store), {"careful": 10}, rng), rng)
        report = rich.harvest(run)
        assert report.accepted_assignments == 10
        assert rich.costs(run) == {"committed_usd": 7.30, "spent_usd": 7.30} and report.spent_usd == 7.30
        assert Decimal(mturk_client(server.url).get_account_balance()["AvailableBalance"]) == Decimal("9992.70")
        # one more HIT would pass the cap
        with pytest.raises(BudgetExceeded, match=r"with \$7\.30 committed already .* cap of \$7\.30"):
            rich.launch_batch(run, "req-1", make_pairs(8, request_id="req-1"), np.random.default_rng(1))

        nine = mturk_config_from_environment({"GEAR_MTURK_ASSIGNMENTS": "9", "GEAR_MTURK_BUDGET_USD": "6.00"})
        assert nine.cost_per_hit == Decimal("5.67")  # 9 x ($0.50 + $0.10 + $0.03): 20% below 10 assignments


def test_masters_and_the_minimum_fee_on_the_wire(s3_endpoint):
    """A $0.01 reward without Masters commits $0.02 an assignment (the $0.01 minimum
    commission); $0.10 with Masters $0.13 ($0.02 + $0.01); the server's accounts agree."""
    with LocalMTurkServer() as server:
        store = s3_store(s3_endpoint)
        for k, (reward, masters, each) in enumerate((("0.01", False, "0.02"), ("0.10", True, "0.13"))):
            run = RunStore(store, f"wire-{k}")
            cfg = MTurkConfig(reward=reward, use_masters=masters, assignments_per_hit=3, budget_usd=1.0)
            requester = MTurkRequester(mturk_client(server.url), ENV, cfg, store)
            before = server.backend.balance
            (hit_id,) = requester.launch_batch(run, "req-0", make_pairs(8), np.random.default_rng(k))
            assert cfg.cost_per_hit == 3 * Decimal(each)
            assert before - server.backend.balance == 3 * Decimal(each)
            assert requester.costs(run)["committed_usd"] == float(3 * Decimal(each))
            sent = server.backend.hits[hit_id].params
            assert sent["Reward"] == reward
            has_masters = any(q["QualificationTypeId"] == "2ARFPLSP75KLA8M8DH1HTEQVJT3SY6"
                              for q in sent.get("QualificationRequirements", []))
            assert has_masters == masters


def test_the_budget_is_checked_again_before_each_create_hit(s3_endpoint):
    """Two HITs fit the cap when the batch starts; another launch commits $0.60 while the
    first HIT is created, so the second CreateHIT is refused, not sent."""
    with LocalMTurkServer() as server:
        store = s3_store(s3_endpoint)
        run = RunStore(store, "racing")
        cfg = MTurkConfig(assignments_per_hit=3, budget_usd=3.78)  # 2 x 3 x $0.63
        client = mturk_client(server.url)
        requester = MTurkRequester(client, ENV, cfg, store)

        def other_launch(**kwargs):  # another process records a HIT of its own (1 x $0.60)
            if not store.exists(f"{run.base}/mturk/hits/other.json"):
                store.put_bytes(f"{run.base}/mturk/hits/other.json", json.dumps(
                    {"hit_key": "other", "hit_id": "OTHERHIT", "request_id": "x", "reward": "0.50",
                     "max_assignments": 1, "masters": False}).encode())

        client.meta.events.register("before-call.mturk.CreateHIT", other_launch)
        with pytest.raises(BudgetExceeded, match=r"1 HIT of 3 assignments costs \$1\.89 .* with \$2\.49 committed "
                                                 r"already that passes the budget cap of \$3\.78"):
            requester.launch_batch(run, "req-0", make_pairs(16), np.random.default_rng(0))
        assert server.backend.calls.count("CreateHIT") == 1 and len(server.backend.hits) == 1
        assert requester.committed(run) == Decimal("2.49")


@pytest.mark.parametrize("given,sent", [("0.5", "0.50"), ("5E-1", "0.50"), (" 0.50", "0.50"), ("0.500", "0.50"),
                                        ("1", "1.00"), ("0.50\n", "0.50"), ("+0.05", "0.05"), ("12.3", "12.30")])
def test_rewards_are_sent_with_two_decimals(given, sent):
    assert parse_reward(given) == sent
    assert MTurkConfig(reward=given).reward == sent
    assert mturk_config_from_environment({"GEAR_MTURK_REWARD": given}).reward == sent


@pytest.mark.parametrize("given", ["0", "0.00", "-0.50", "nan", "NaN", "inf", "-inf", "0.005", "0.505", "abc",
                                   "0,50", "$0.50", "1_0", "0x10", "1e400"])
def test_rewards_mturk_would_refuse_are_refused_naming_the_value(given):
    with pytest.raises(ValueError) as info:
        mturk_config_from_environment({"GEAR_MTURK_REWARD": given})
    assert str(info.value).startswith(f"GEAR_MTURK_REWARD={given!r} is not accepted: ")
    assert "above 0 in whole cents" in str(info.value)
    with pytest.raises(ValueError, match="above 0 in whole cents, e.g. '0.50'"):
        MTurkConfig(reward=given)


@pytest.mark.parametrize("given", ["nan", "inf", "-inf", "-1", "0", "0.00", "lots", "6 dollars", "1e999"])
def test_budgets_must_be_finite_and_positive(given):
    with pytest.raises(ValueError) as info:
        mturk_config_from_environment({"GEAR_MTURK_BUDGET_USD": given})
    assert str(info.value).startswith(f"GEAR_MTURK_BUDGET_USD={given!r} is not accepted: cap on dollars")
    with pytest.raises(ValueError, match="is not accepted: give a finite number of dollars above 0"):
        parse_budget(given)
    for value in (float("nan"), float("inf"), 0.0, -2.5):
        with pytest.raises(ValueError, match=r"budget_usd .* is not accepted: give a finite number"):
            MTurkConfig(budget_usd=value)
    assert parse_budget(" 6.00") == Decimal("6.00")
    assert mturk_config_from_environment({"GEAR_MTURK_BUDGET_USD": "6.00"}).budget_usd == 6.0


def test_other_settings_are_validated_too():
    for var, value in (("GEAR_MTURK_ASSIGNMENTS", "0"), ("GEAR_MTURK_ASSIGNMENTS", "ten"),
                       ("GEAR_MTURK_ASSIGNMENTS", "1001"), ("GEAR_MTURK_MASTERS", "yes"),
                       ("GEAR_MTURK_PRODUCTION", "true"), ("GEAR_MTURK_UNREADABLE", "ignore")):
        with pytest.raises(ValueError, match=f"^{var}='{value}' is not accepted: "):
            mturk_config_from_environment({var: value})
    with pytest.raises(ValueError, match="GEAR_MTURK_PRODUCTION=1 needs GEAR_MTURK_BUDGET_USD"):
        mturk_config_from_environment({"GEAR_MTURK_PRODUCTION": "1"})
    cfg = mturk_config_from_environment({"GEAR_MTURK_MASTERS": "0", "GEAR_MTURK_UNREADABLE": "reject"})
    assert (cfg.use_masters, cfg.on_unreadable) == (False, "reject")


def test_a_bad_setting_stops_gear_run_before_any_work(prefect_harness, tmp_path, capsys, monkeypatch):
    from flows.cli import main as cli_main

    data_dir = tmp_path / "data"
    for var, value in (("GEAR_MTURK_REWARD", "0.005"), ("GEAR_MTURK_BUDGET_USD", "nan")):
        with monkeypatch.context() as env:
            env.setenv(var, value)
            assert cli_main(["run", "--labeler", "mturk", "--data-dir", str(data_dir)]) == 2
        err = capsys.readouterr().err
        assert f"gear: error: {var}='{value}' is not accepted: " in err
    assert not data_dir.exists()  # nothing was created
