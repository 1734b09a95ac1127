"""Full in-process missions over the in-memory bus: tracking, radio, failsafe, determinism, replay.

These run the real cores (simulator, agents, gcs) on one simulated clock. The
thesis' behaviours (J. Oh, 2021, Scenario I cases 1-2 and Scenario II cases
1-2) are asserted on fixed seeds.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cotrack.config import load_scenario
from missions.runner import WALL_CLOCK_KEYS, Mission, run_mission


def _read_trace(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.reader(f))
    header, data = rows[0], np.array(rows[1:], dtype=float)
    return {h: data[:, i] for i, h in enumerate(header)}


@pytest.fixture(scope="module")
def urban_runs(tmp_path_factory):
    """urban-2x3 (lossless, Scenario I case 3) on 5 fixed seeds."""
    out = {}
    for seed in range(5):
        d = tmp_path_factory.mktemp(f"urban{seed}")
        s = load_scenario("urban-2x3", {"mission.seed": seed, "mission.duration_s": 90.0})
        out[seed] = (run_mission(s, d, figures=False), d)
    return out


@pytest.mark.xfail(strict=True, reason="not reached yet (issue 5): RMSE 10.1-17.9 m on seeds 1-4 and 49.9 m on "
                                       "seed 0 (two UAVs for three targets: target 2 is off by more than 30 m "
                                       "from 7 to 75 s, target 3 from 30 to 64 s, up to 177 m) (session 17)")
def test_urban_2x3_tracks_all_targets_on_five_seeds(urban_runs):
    for seed, (summary, _) in urban_runs.items():
        assert summary["success"], f"seed {seed} failed at {summary['failure_time_s']} s"
        assert summary["rmse_m"] < 20.0, f"seed {seed}: RMSE {summary['rmse_m']:.1f} m"
        assert summary["max_uncertainty_m"] < summary_threshold()


def test_urban_2x3_succeeds_on_five_seeds(urban_runs):
    for seed, (summary, _) in urban_runs.items():
        assert summary["success"], f"seed {seed} failed at {summary['failure_time_s']} s"
        assert summary["max_uncertainty_m"] < summary_threshold()
    # where the strict test above stands (a regression guard while it is not reached): the median
    # seed under 20 m (a fourth seed sits at 19.5-20.5 m, on the line, and crosses it with any change
    # of the agents' arithmetic)
    rmse = sorted(summary["rmse_m"] for summary, _ in urban_runs.values())
    assert rmse[2] < 20.0, rmse


def summary_threshold() -> float:
    return load_scenario("urban-2x3").mission.failure_uncertainty_m


def test_roll_tracks_command_and_failsafe_never_triggers(urban_runs):
    s = load_scenario("urban-2x3")
    tau = 1.0 / s.uavs.roll_gain
    for seed, (summary, d) in urban_runs.items():
        assert summary["failsafe_entries"] == 0
        tr = _read_trace(d / "trace.csv")
        t = tr["t"]
        for u in (1, 2):
            roll, cmd, fs = tr[f"uav{u}_roll"], tr[f"uav{u}_roll_cmd"], tr[f"uav{u}_failsafe"]
            assert not fs.any()
            changed = np.r_[True, np.abs(np.diff(cmd)) > 1e-9]
            last_change = np.maximum.accumulate(np.where(changed, t, -np.inf))
            settled = (t - last_change) >= 3.5 * tau
            assert settled.sum() > 50
            err = np.degrees(np.abs(roll[settled] - cmd[settled]))
            assert err.max() < 2.0, f"seed {seed} UAV {u}: roll error {err.max():.2f} deg once settled"


def test_same_seed_same_summary_byte_for_byte(tmp_path):
    s = load_scenario("demo", {"mission.duration_s": 15.0})
    a = run_mission(s, tmp_path / "a", figures=False)
    b = run_mission(s, tmp_path / "b", figures=False)
    for k in WALL_CLOCK_KEYS:
        a.pop(k, None)
        b.pop(k, None)
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)
    ta = (tmp_path / "a" / "trace.csv").read_bytes()
    assert ta == (tmp_path / "b" / "trace.csv").read_bytes()


def test_summary_keys_and_files(tmp_path):
    s = load_scenario("demo", {"mission.duration_s": 10.0})
    summary = run_mission(s, tmp_path, figures=True)
    for key in ("scenario", "seed", "success", "failure_time_s", "uncertainty_definition", "max_uncertainty_m",
                "per_target", "rmse_m", "nees_mean", "agents", "link_probability", "delivery_ratio",
                "fim_trace_cumulative", "planner_ms", "sim_s", "wall_s", "config_sha256"):
        assert key in summary
    assert set(summary["planner_ms"]) >= {"median", "p95"}
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["config_sha256"] == summary["config_sha256"]
    for name in ("trace.csv", "bearings.csv", "estimates.csv", "map.png", "uncertainty.png", "links.png"):
        assert (tmp_path / name).stat().st_size > 0


def test_replay_reproduces_the_ground_station(tmp_path):
    from missions.replay import replay_dir

    s = load_scenario("demo", {"mission.duration_s": 20.0})
    run_mission(s, tmp_path, figures=False)
    r = replay_dir(tmp_path)
    assert r["bearings"] > 50 and r["updates"] > 50
    assert r["match"], r
    assert r["max_abs_diff_x"] <= 1e-9 and r["max_abs_diff_P"] <= 1e-9


def test_radio_counters_are_conserved():
    s = load_scenario("urban-5x9", {"mission.duration_s": 12.0})
    m = Mission(s)
    for k in range(int(round(s.mission.duration_s / m.dt)) + 1):
        m.step(k * m.dt)
    c = m.gcs.radio.counters()
    links = c["links"]
    assert links, "no packet crossed the air"
    dropped = 0
    for row in links.values():
        assert row["sent"] == row["delivered"] + row["dropped"]
        dropped += row["dropped"]
    assert dropped > 0  # the radio of urban-5x9 is lossy
    for row in c["flows"].values():
        assert row["sent"] == row["delivered"] + row["dropped"] + row["in_flight"]


def test_lossless_station_equals_agents_fused_estimate():
    s = load_scenario("urban-2x3", {"mission.duration_s": 20.0, "channel.lossless": True})
    m = Mission(s)
    for k in range(int(round(s.mission.duration_s / m.dt)) + 1):
        m.step(k * m.dt)
    t = s.mission.duration_s - 1.0  # every packet sent before t has arrived (latency << 1 s)
    gs = m.gcs.station.estimate(t)
    for a in m.agents.values():
        est = a.estimator.estimate(t)
        assert est.keys() == gs.keys()
        for tid, (x, P) in gs.items():
            np.testing.assert_allclose(est[tid][0], x, rtol=1e-7, atol=1e-6)
            np.testing.assert_allclose(est[tid][1], P, rtol=1e-7, atol=1e-8)


def test_vehicle_without_agent_enters_failsafe_orbit():
    s = load_scenario("urban-2x3", {"mission.duration_s": 30.0})
    m = Mission(s)
    # UAV 2 loses its agent: nothing commands its vehicle any more.
    del m.bus.routes["agent:2"]
    m.order.remove("agent:2")
    for k in range(int(round(s.mission.duration_s / m.dt)) + 1):
        m.step(k * m.dt)
    snap = m.sim.truth_snapshot()
    assert bool(snap["failsafe"][1]) and not bool(snap["failsafe"][0])
    assert m.sim.counters()["failsafe_entries"] == 1


def test_an_agent_whose_vehicle_leaves_guided_withholds_its_plans_and_the_team_drops_it():
    """A ground station's LOITER takes UAV 1 from its agent: the agent stops sharing plans its vehicle does not
    fly (its team planned around a UAV that was not coming), the peer drops it after plan_timeout_periods,
    and takes it back once the vehicle is in GUIDED again."""
    from sim_bridge.core import MODE_GUIDED, MODE_LOITER

    s = load_scenario("urban-2x3", {"mission.duration_s": 60.0})
    m = Mission(s)
    period, timeout = s.planner.period_s, s.planner.plan_timeout_periods
    k, t_loiter = 0, 10.0
    t_back = t_loiter + (timeout + 3) * period

    def run_to(t_end: float) -> None:
        nonlocal k
        while k * m.dt <= t_end + 1e-9:
            m.step(k * m.dt)
            k += 1

    run_to(t_loiter)
    assert 1 in m.agents[2].plan_peers and m.agents[1].counts["plans_withheld_not_guided"] == 0
    m.sim.mode[0] = MODE_LOITER  # as `mode loiter` from MAVProxy
    run_to(t_back)
    assert m.agents[1].counts["plans_withheld_not_guided"] >= timeout
    assert 1 not in m.agents[2].plan_peers
    m.sim.mode[0] = MODE_GUIDED
    run_to(t_back + 3 * period)
    assert 1 in m.agents[2].plan_peers


def test_j2_single_j1_circles_j1_j2_reaches_the_target(tmp_path):
    """Thesis Scenario I cases 1-2 (Figures 13-15), with the thesis' timing (each plan computed at its
    period's start, ``planner.lead_frames = 0``): on this seed the default one-frame lead loses the
    target again near the end of the 120 s (measured over seeds 8-39: the same two losses in 32 runs
    either way, RMSE 6.4 against 7.6 m, paired difference within 1.5 standard errors)."""
    res = {}
    for obj in ("j1", "j1+j2"):
        s = load_scenario("j2-single", {"planner.objective": obj, "planner.lead_frames": 0})
        m = Mission(s)
        for k in range(int(round(s.mission.duration_s / m.dt)) + 1):
            m.step(k * m.dt)
        res[obj] = (m.gcs.station.summary(), m.agents[1].plan_log)
    assert res["j1"][0]["success"] is False
    ft = res["j1"][0]["failure_time_s"]  # a frame's time as the trace writes it (it said 6.3999999999999995)
    assert ft == round(ft, 9) and abs(ft * 10 - round(ft * 10)) < 1e-9 and len(repr(ft)) <= 8, ft
    assert res["j1+j2"][0]["success"] is True
    log = res["j1+j2"][1]
    w2 = np.array([r[2] for r in log])
    assert w2[0] > 0.3           # far, uncertain target: J2 drives
    assert w2[-5:].max() == 0.0  # once bearings arrive, w2 falls to 0 and stays there
    # With J1 alone every candidate scores the same: the first input, full bank, circling.
    rolls = np.array([r[1] for r in res["j1"][1]])
    assert np.allclose(rolls, rolls[0]) and abs(rolls[0]) == pytest.approx(
        load_scenario("j2-single").uavs.roll_limit_rad)


def test_relay_2x1_comm_awareness_raises_link_probability_and_fim():
    """Thesis Scenario II cases 1-2 (Figures 17-20): the thesis' beta alone, then with the relay roles.

    Means over three seeds (the camera noise and the radio's draws): on one
    seed the gain of the relay role over beta alone ranged from 0.01 to 0.35.
    """
    link: dict[str, list[float]] = {"off": [], "beta": [], "relays": []}
    fim: dict[str, list[float]] = {c: [] for c in link}
    for seed in (1, 2, 3):
        for case, over in (("off", {"planner.comm_aware": False}),
                           ("beta", {"planner.comm_aware": True, "planner.relays_max": 0}),
                           ("relays", {"planner.comm_aware": True})):
            s = load_scenario("relay-2x1", {**over, "mission.duration_s": 120.0, "mission.seed": seed})
            m = Mission(s)
            relayed = False
            for k in range(int(round(s.mission.duration_s / m.dt)) + 1):
                m.step(k * m.dt)
                relayed |= any(a.assignment.relay_point(u) is not None for u, a in m.agents.items())
            # one UAV of two relays for the other, far from the ground station, only where the role is on
            assert relayed == (case == "relays"), (seed, case)
            summary = m.gcs.station.summary()
            link[case].append(float(np.mean(list(summary["link_probability"].values()))))
            fim[case].append(summary["fim_trace_cumulative"])
    mean = {c: np.mean(v) for c, v in link.items()}
    fim_mean = {c: np.mean(v) for c, v in fim.items()}
    assert mean["beta"] > mean["off"] + 0.1 and fim_mean["beta"] > fim_mean["off"]
    # the relay raises the link further (measured: 0.24, 0.47 and 0.60 for off, beta and relays)
    assert mean["relays"] > mean["beta"] + 0.05 and fim_mean["relays"] > fim_mean["off"]


def test_cli_run_and_bad_scenario(tmp_path):
    r = subprocess.run([sys.executable, "-m", "missions.cli", "run", "demo", "--duration", "5", "--quiet",
                        "--no-figures", "--out", str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "summary.json").read_text())["sim_s"] == 5.0
    r = subprocess.run([sys.executable, "-m", "missions.cli", "run", "demo", "--duration", "-1"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "mission.duration_s" in r.stderr and "Traceback" not in r.stderr


def test_bus_resolves_each_address_once_and_follows_route_changes():
    from cotrack.nodes import Outgoing
    from missions.bus import InMemoryBus

    class Sink:
        def __init__(self):
            self.got = []

        def handle(self, msg, now):
            self.got.append(msg)
            return [Outgoing("agent:9", f"re:{msg}")] if msg == "ping" else []

        def tick(self, now):
            return []

    kind, one = Sink(), Sink()
    bus = InMemoryBus({"agent": kind, "agent:2": one})
    bus.deliver([Outgoing("agent:2", "a"), Outgoing("agent:3", "b"), Outgoing("ground", "c")], 0.0)
    assert one.got == ["a"] and kind.got == ["b"] and bus.undeliverable["ground"] == 1
    del bus.routes["agent:2"]  # the full address no longer wins over its kind
    bus.deliver([Outgoing("agent:2", "d")], 0.0)
    assert kind.got == ["b", "d"]
    bus.routes["ground"] = one
    bus.routes.pop("agent")
    bus.deliver([Outgoing("ground", "ping"), Outgoing("agent:3", "e")], 0.0)
    assert one.got == ["a", "ping"] and bus.undeliverable["agent:3"] == 1 and bus.undeliverable["agent:9"] == 1
    assert bus.delivered["agent:2"] == 2 and set(bus.busy_s) == {"agent", "agent:2", "ground"}


def _spy_plans(monkeypatch):
    """Record every plan computed (uav, now, t_start) and applied (uav, now, t_start, own-state error)."""
    import uav_agent.core as agent_core

    computed, applied = [], []
    compute, apply = agent_core.AgentCore._compute_plan, agent_core.AgentCore._apply_plan

    def spy_compute(self, now, t_start):
        computed.append((self.uav_id, now, t_start))
        return compute(self, now, t_start)

    def spy_apply(self, p, now):
        o = self.own
        applied.append((self.uav_id, now, p.t_start, (p.own.n - o.n, p.own.e - o.e, p.own.chi - o.chi,
                                                       p.own.roll - o.roll)))
        return apply(self, p, now)

    monkeypatch.setattr(agent_core.AgentCore, "_compute_plan", spy_compute)
    monkeypatch.setattr(agent_core.AgentCore, "_apply_plan", spy_apply)
    return computed, applied


@pytest.mark.parametrize("uavs", [2, 3])
def test_plans_are_computed_a_frame_ahead_from_the_predicted_state(monkeypatch, uavs):
    """planner.lead_frames = 1: each plan is computed one camera frame before the tick that starts its
    period, from the own state predicted to that tick, which is the state the vehicle then has (the
    same aircraft model, the command held); it is flown, logged and shared from that tick. With 3 UAVs
    the staggered starts (k 2/3 s) fall between frames: the plan starts at the next frame."""
    s = load_scenario("urban-2x3", {"mission.seed": 2, "mission.duration_s": 20.0, "uavs.count": uavs})
    assert s.planner.lead_frames == 1
    computed, applied = _spy_plans(monkeypatch)
    m = Mission(s)
    for k in range(int(round(s.mission.duration_s / m.dt)) + 1):
        m.step(k * m.dt)
    frame, period = 1.0 / s.camera.rate_hz, s.planner.period_s
    for u, a in m.agents.items():
        offset = (u - 1) * period / s.uavs.count
        starts = np.array([t for uid, _, t in computed if uid == u])
        due = offset + period * np.arange(starts.size)
        assert np.all((starts >= due - 1e-9) & (starts < due + frame - 1e-9)), (starts, due)
        # one frame ahead, except the very first plan at t = 0 (no earlier frame)
        assert all(now == pytest.approx(t - frame) or t == now == 0.0 for uid, now, t in computed if uid == u)
        assert [r[0] for r in a.plan_log] == pytest.approx([t for uid, _, t, _ in applied if uid == u])
        assert len(a.planner_s) - len(a.plan_log) in (0, 1)  # the last may be computed, not yet flown
    for _, now, t_start, err in applied:
        assert now == pytest.approx(t_start)
        assert np.max(np.abs(err)) < 1e-9, err


def test_a_late_or_failing_plan_is_neither_stale_nor_retried(monkeypatch):
    """A tick that skips the frame a plan was computed for plans afresh for its own time; a plan whose
    application raises is dropped (the tick error is counted) and the next period is planned as usual."""
    import uav_agent.core as agent_core

    s = load_scenario("urban-2x3", {"mission.seed": 1, "mission.duration_s": 10.0})
    m = Mission(s)
    a = m.agents[1]
    computed, applied = _spy_plans(monkeypatch)
    skip = (2.0, 2.3)  # agent 1 gets no tick in (2.0, 2.3): its 2.0 s plan was computed at 1.9
    tick = agent_core.AgentCore.tick
    monkeypatch.setattr(agent_core.AgentCore, "tick",
                        lambda self, now: [] if self is a and skip[0] - 1e-9 <= now < skip[1] - 1e-9
                        else tick(self, now))
    for k in range(31):
        m.step(k * m.dt)
    late = [r for r in applied if r[0] == 1 and r[1] == pytest.approx(2.3)]
    assert late and late[0][2] == pytest.approx(2.3) and np.max(np.abs(late[0][3])) < 1e-9
    assert (1, pytest.approx(2.3), pytest.approx(2.3)) in [(u, n, t) for u, n, t in computed]
    assert a.plan_log[-1][0] == pytest.approx(2.3)

    boom = {"left": 1}
    apply = agent_core.AgentCore._apply_plan

    def failing(self, p, now):
        if self is a and boom["left"]:
            boom["left"] -= 1
            raise RuntimeError("injected")
        return apply(self, p, now)

    monkeypatch.setattr(agent_core.AgentCore, "_apply_plan", failing)
    n_plans = len(a.plan_log)
    for k in range(31, 101):
        m.step(k * m.dt)
    assert a.rejected["tick_error:RuntimeError"] == 1
    times = [r[0] for r in a.plan_log[n_plans:]]
    assert times == pytest.approx([6.0, 8.0, 10.0])  # 4.0 failed once and is not flown again
    assert m.sim.counters()["failsafe_entries"] == 0  # the roll command kept flowing


class _DeferredExecutor:
    """An executor that runs each job only when its result is asked for: the latest a planner thread
    could finish it, so a plan that read live agent state instead of its snapshot would see every
    change of the frames in between."""

    def submit(self, fn, /, *args, **kwargs):
        from concurrent.futures import Future

        class Deferred(Future):
            def result(self, timeout=None):
                if not self.done():
                    try:
                        self.set_result(fn(*args, **kwargs))
                    except BaseException as exc:  # noqa: BLE001 - handed to the caller, as a thread would
                        self.set_exception(exc)
                return super().result(timeout)

        return Deferred()

    def shutdown(self, wait=True):
        pass


def _with_executors(m: Mission, kind: str) -> list:
    """Give every agent of ``m`` a plan executor: ``thread`` (as the SITL agent, without --plan-inline),
    ``deferred`` (:class:`_DeferredExecutor`) or ``inline`` (none)."""
    from concurrent.futures import ThreadPoolExecutor

    pools = []
    if kind != "inline":
        for a in m.agents.values():
            a.plan_executor = ThreadPoolExecutor(max_workers=1) if kind == "thread" else _DeferredExecutor()
            pools.append(a.plan_executor)
    return pools


def _fly(m: Mission, pools: list, *others: Mission) -> None:
    try:
        for k in range(int(round(m.s.mission.duration_s / m.dt)) + 1):
            for x in (m, *others):
                x.step(k * x.dt)
    finally:
        for a in m.agents.values():
            a.close()
        for pool in pools:
            pool.shutdown(wait=True)


@pytest.mark.parametrize("kind, lead", [("thread", 1), ("deferred", 1), ("deferred", 12)])
def test_plans_off_the_tick_equal_the_inline_plans(kind, lead):
    """Each plan is computed from the snapshot taken when it is submitted, while the ticks run on, and
    taken (waited for) when its period starts: over a whole lossy mission every plan flown, the agents'
    filters and the station's estimates equal those of inline planning bit for bit. With a planner
    thread, and with the job run only when its period starts after a lead of 12 frames (peers' plans,
    bearings and the allocation all change in between: a plan reading any of them live would differ)."""
    s = load_scenario("relay-2x1", {"mission.seed": 3, "mission.duration_s": 30.0, "planner.lead_frames": lead})
    inline, other = Mission(s), Mission(s)
    pools = _with_executors(other, kind)
    _fly(other, pools, inline)
    for u, a in inline.agents.items():
        b = other.agents[u]
        assert len(a.plan_log) >= 14 and b.plan_log == a.plan_log
        at_zero = int(b.plan_log[0][0] == 0.0)  # a plan for t = 0 has no earlier frame: computed inline
        assert len(b.plan_wait_s) == len(b.plan_log) - at_zero and a.plan_wait_s == []
        for ea, eb in zip(a.estimator.estimate_arrays(), b.estimator.estimate_arrays()):
            assert np.array_equal(np.asarray(ea), np.asarray(eb))
    for ea, eb in zip(inline.gcs.station.estimator.estimate_arrays(), other.gcs.station.estimator.estimate_arrays()):
        assert np.array_equal(np.asarray(ea), np.asarray(eb))


@pytest.mark.parametrize("kind", ["inline", "thread"])
def test_a_failing_plan_is_counted_and_its_period_skipped(monkeypatch, kind):
    """The planner's exception is counted once as a tick error (inline at the tick that computes it, on
    the thread at the tick that starts its period); that period is not flown nor retried every tick, the
    next one is planned and flown as usual, and the vehicle keeps its commands."""
    import uav_agent.planner as planner_mod

    s = load_scenario("urban-2x3", {"mission.seed": 1, "mission.duration_s": 12.0})
    m = Mission(s)
    pools = _with_executors(m, kind)
    a = m.agents[1]
    plan = planner_mod.Planner.plan
    boom = {"left": 1}

    def failing(self, t_start, *args, **kw):
        if self is a.planner and t_start > 3.0 and boom["left"]:
            boom["left"] -= 1
            raise RuntimeError("injected")
        return plan(self, t_start, *args, **kw)

    monkeypatch.setattr(planner_mod.Planner, "plan", failing)
    _fly(m, pools)
    assert boom["left"] == 0 and a.rejected["tick_error:RuntimeError"] == 1
    assert [r[0] for r in a.plan_log] == pytest.approx([0.0, 2.0, 6.0, 8.0, 10.0, 12.0])  # 4.0 failed
    assert m.sim.counters()["failsafe_entries"] == 0


def test_j2_single_with_the_default_timing_reaches_and_keeps_the_target():
    """The thesis' Scenario I cases 1-2 property with the one-frame plan lead, over seeds: J1+J2 always
    reaches the target and w2 is 0 for most of the rest of the mission (measured on seeds 8-39: the
    share of the last two thirds' plans with w2 > 0 is 5.9 % on average with the lead, 3.0 % without)."""
    share = []
    for seed in range(6):
        s = load_scenario("j2-single", {"mission.seed": seed})
        m = Mission(s)
        for k in range(int(round(s.mission.duration_s / m.dt)) + 1):
            m.step(k * m.dt)
        assert m.gcs.station.summary()["success"], seed
        w2 = np.array([r[2] for r in m.agents[1].plan_log])
        assert w2[0] > 0.3 and (w2 == 0.0).any(), seed
        share.append(float((w2[len(w2) // 3:] > 0.0).mean()))
    assert np.median(share) < 0.1, share


# ------------------------------------------------ replay of a damaged record


@pytest.fixture(scope="module")
def replay_record(tmp_path_factory):
    """A real record (urban-2x3, 10 s, roads on), made once and copied by each case."""
    d = tmp_path_factory.mktemp("record")
    run_mission(load_scenario("urban-2x3", {"mission.seed": 0, "mission.duration_s": 10.0}), d, figures=False)
    return d


def _cli_replay(d: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "missions.cli", "replay", str(d)], capture_output=True, text=True)


def _edit_json(path: Path, edit) -> None:
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))


def _edit_csv_line(path: Path, line: int, edit) -> None:
    """Replace the fields of 1-based ``line`` of a record's CSV file by ``edit(fields)``."""
    lines = path.read_bytes().decode().split("\r\n")  # _write_csv ends each row with \r\n
    lines[line - 1] = ",".join(edit(lines[line - 1].split(",")))
    path.write_bytes("\r\n".join(lines).encode())


def _tear(path: Path, size: int) -> int:
    """Keep the first ``size`` bytes (``head -c``); the line the cut falls in."""
    data = path.read_bytes()
    assert len(data) > size and data[size - 1:size] != b"\n", "the cut must fall inside a line"
    path.write_bytes(data[:size])
    return data[:size].count(b"\n") + 1


def _write(path: Path, text: str) -> None:
    # a damage without a line number: write_text's return (the characters written) would read as one
    path.write_text(text)


def _set_field(i: int, value: str):
    return lambda fields: fields[:i] + [value] + fields[i + 1:]


# (file damaged, damage returning the line it damaged or None, words the message must hold)
_DAMAGE = {
    "empty-json-object": ("estimator.json", lambda p: _write(p, "{}\n"), "missing key"),
    "unknown-cfg-key": ("estimator.json", lambda p: _edit_json(p, lambda m: m["cfg"].update(bogus=1)),
                        "unknown key 'bogus'"),
    "cfg-value-not-a-number": ("estimator.json", lambda p: _edit_json(p, lambda m: m["cfg"].update(step_s="x")),
                               "step_s"),
    "bad-json": ("estimator.json", lambda p: _write(p, p.read_text()[:40]), "bad JSON"),
    "torn-bearings": ("bearings.csv", lambda p: _tear(p, 3000), "incomplete"),
    "non-numeric-bearing": ("bearings.csv", lambda p: _edit_csv_line(p, 4, _set_field(5, "abc")) or 4, "az"),
    "non-integer-target": ("bearings.csv", lambda p: _edit_csv_line(p, 6, _set_field(8, "1.5")) or 6,
                           "target_id"),
    "short-estimate-row": ("estimates.csv", lambda p: _edit_csv_line(p, 3, lambda f: f[:-1]) or 3,
                           "expected 22 fields, got 21"),
    "bad-header": ("priors.csv", lambda p: _edit_csv_line(p, 1, _set_field(2, "y0")) or 1, "header"),
    "prior-not-positive-definite": ("priors.csv", lambda p: _edit_csv_line(p, 2, _set_field(6, "-1.0")) or 2,
                                    "positive definite"),
    "missing-file": ("priors.csv", lambda p: p.unlink(), "missing"),
}


@pytest.mark.parametrize("case", sorted(_DAMAGE))
def test_replay_of_a_damaged_record_names_the_file_and_line(replay_record, tmp_path, case):
    import shutil

    name, damage, words = _DAMAGE[case]
    d = tmp_path / "run"
    shutil.copytree(replay_record, d)
    line = damage(d / name)
    r = _cli_replay(d)
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith("cotrack replay: error: ") and r.stderr.count("\n") == 1, r.stderr
    assert str(d / name) in r.stderr and words in r.stderr, r.stderr
    if line is not None:
        assert f"line {line}:" in r.stderr, r.stderr


def test_replay_of_an_intact_copy_of_the_record_succeeds(replay_record, tmp_path):
    """The control of the damage cases: the copy itself replays (so each failure above is its damage)."""
    import shutil

    d = tmp_path / "run"
    shutil.copytree(replay_record, d)
    r = _cli_replay(d)
    assert r.returncode == 0 and "reproduced" in r.stdout, (r.stdout, r.stderr)


def test_replay_of_an_older_record_takes_the_defaults_of_missing_settings(replay_record, tmp_path):
    """A record written before a filter setting existed lacks its key: the setting takes its default
    (the filter of that run had none), and the comparison says whether the record still reproduces:
    here the run used the default, so it does. A record without ``roads`` (before the road-aware
    filter) replays without roads and reports the difference (exit 1), never a usage error."""
    import shutil

    from cotrack.config import EstimatorConfig

    d = tmp_path / "run"
    shutil.copytree(replay_record, d)
    assert json.loads((d / "estimator.json").read_text())["cfg"]["road_gate_sigma"] == EstimatorConfig().road_gate_sigma
    _edit_json(d / "estimator.json", lambda m: m["cfg"].pop("road_gate_sigma"))
    r = _cli_replay(d)
    assert r.returncode == 0 and "reproduced" in r.stdout, (r.stdout, r.stderr)
    _edit_json(d / "estimator.json", lambda m: m.pop("roads"))
    r = _cli_replay(d)
    assert r.returncode == 1 and "DIFFERS" in r.stdout and "Traceback" not in r.stderr, (r.stdout, r.stderr)


def _keep_lines(path: Path, n: int) -> int:
    """Keep the first ``n`` lines of a record's CSV file (a cut at a line boundary); returns the data rows cut."""
    lines = path.read_bytes().split(b"\r\n")[:-1]  # _write_csv ends each row with \r\n
    assert len(lines) > n
    path.write_bytes(b"".join(line + b"\r\n" for line in lines[:n]))
    return len(lines) - n


@pytest.mark.parametrize("name,keep", [("estimates.csv", 1), ("estimates.csv", 41), ("bearings.csv", 40)],
                         ids=["estimates-header-only", "estimates-40-rows", "bearings-39-rows"])
def test_replay_of_a_record_cut_at_a_line_counts_the_missing_updates(replay_record, tmp_path, name, keep):
    """A record cut at a line boundary still parses: the updates it lacks (estimates cut) or that the
    replay cannot make (bearings cut) are counted on their side, and the record is not "reproduced"."""
    import shutil

    from missions.replay import replay_dir

    d = tmp_path / "run"
    shutil.copytree(replay_record, d)
    whole = replay_dir(d)
    assert whole["match"] and whole["missing"] == 0 and whole["updates"] > 41
    cut = _keep_lines(d / name, keep)
    r = replay_dir(d)
    assert not r["match"] and r["max_abs_diff_x"] < 1e-9 and r["max_abs_diff_P"] < 1e-9  # what is left agrees
    if name == "estimates.csv":
        assert (r["updates"], r["missing_in_record"], r["missing_in_replay"]) == (keep - 1, cut, 0)
        words = f"{cut} updates of the replay missing from estimates.csv"
    else:
        assert r["missing_in_record"] == 0 and r["missing_in_replay"] > 0
        assert r["updates"] + r["missing_in_replay"] == whole["updates"]
        words = f"{r['missing_in_replay']} updates of estimates.csv missing from the replay"
    assert r["missing"] == r["missing_in_record"] + r["missing_in_replay"]
    p = _cli_replay(d)
    assert p.returncode == 1 and "Traceback" not in p.stderr, (p.stdout, p.stderr)
    assert "DIFFERS" in p.stdout and "reproduced" not in p.stdout and words in p.stdout, p.stdout
    assert p.stdout.count("\n") == 1, p.stdout


def test_a_mission_without_targets_runs_and_writes_every_output(tmp_path):
    """targets.count = 0 is a valid scenario (the UAVs fly, the radio works, nothing is scored): the run
    ends normally with all its outputs; the link figure uses the link series' own times (there are no
    truth samples)."""
    from missions.runner import RUN_OUTPUTS

    s = load_scenario("urban-2x3", {"targets.count": 0, "mission.duration_s": 5.0})
    summary = run_mission(s, tmp_path, figures=True)
    assert summary["success"] and summary["rmse_m"] is None and summary["per_target"] == {}
    assert all((tmp_path / name).stat().st_size > 0 for name in RUN_OUTPUTS if name != "w2.png")


@pytest.mark.parametrize("step_ne, angle", [((0.0, 1.0), 0.0), ((1.0, 0.0), 90.0), ((0.0, -2.0), 180.0),
                                            ((-1.0, 0.0), -90.0), ((0.0, 0.0), 0.0)])
def test_the_maps_end_marker_points_along_the_last_step(step_ne, angle):
    """The map's end-of-track triangle (``>`` points east, plot x) turns to the heading: north is +90 deg."""
    from missions.figures import _heading_marker

    def rotation(track):
        m = _heading_marker(np.array(track, dtype=float)).get_transform().get_matrix()
        return np.degrees(np.arctan2(m[1, 0], m[0, 0]))

    turned = rotation([[100.0, 200.0], [100.0 + step_ne[0], 200.0 + step_ne[1]]]) - rotation([[0, 0], [0, 0]])
    assert (turned - angle + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-9)


def test_the_map_shows_the_city_however_large_a_lost_targets_ellipse(tmp_path, monkeypatch):
    """A lost target's 3-sigma ellipse, kilometres across, zoomed the map out until the city was a speck: the
    view is the city, the tracks, the estimates and the ground station; such an ellipse is said in words."""
    import missions.figures as figures

    seen = {}
    real_save = figures.save_png

    def save(fig, path, **kw):
        ax = fig.axes[0]
        seen["xlim"], seen["ylim"] = ax.get_xlim(), ax.get_ylim()
        seen["texts"] = [t.get_text() for t in ax.get_legend().get_texts()]
        return real_save(fig, path, **kw)

    monkeypatch.setattr(figures, "save_png", save)
    uav = np.array([[[100.0, 100.0]], [[120.0, 130.0]]])
    tgt = np.array([[[200.0, 200.0], [300.0, 300.0]], [[210.0, 200.0], [300.0, 310.0]]])
    est = np.array([[205.0, 199.0], [250.0, 250.0]])
    cov = np.array([np.diag([25.0, 16.0]), np.diag([520.0 ** 2, 400.0 ** 2])])  # T8: 3 sigma = 1560 m
    path = figures.plot_map(tmp_path / "map.png", buildings=np.zeros((0, 5)), road_spacing_m=100.0, size_m=500.0,
                            uav_ne=uav, target_ne=tgt, est_ne=est, est_cov=cov,
                            ground_station_ne=np.array([-275.0, 250.0]), target_ids=[7, 8])
    assert path.stat().st_size > 0
    (e0, e1), (n0, n1) = seen["xlim"], seen["ylim"]
    assert -100.0 < e0 < 0.0 and 500.0 < e1 < 600.0  # the city's width and a margin, not the ellipse's
    assert -400.0 < n0 < -275.0 and 500.0 < n1 < 600.0  # down to the ground station
    named = [t for t in seen["texts"] if "beyond the map" in t]
    assert named == ["T8: 3-sigma 1560 m, beyond the map"]  # the small ellipse is drawn, the huge one named
    assert figures.map_view(500.0, np.array([[np.nan, np.nan]])) == figures.map_view(500.0)
