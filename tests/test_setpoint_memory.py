"""A service whose set point changes for months keeps a bounded number of designs.

The loop forgets the set points a manual one replaces, the service forgets them once it
has sent the new design, and the designs memoized in memory are the most recent
:data:`~daemon.control.design.MEMO_DESIGNS`: a set point used again is prepared again (from
the directory cache) and serves the same design.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hil import Daemon
from mcap.reader import make_reader
from test_loop import Sink

from daemon.config import load_section
from daemon.control import design
from daemon.control.adp import AdpController
from daemon.control.adp_settings import AdpSettings
from daemon.control.base import Controller
from daemon.control.design import MEMO_DESIGNS, compute_design
from daemon.estimation.estimator import EstimatorSettings
from daemon.estimation.offset_free import DesignMode, with_estimator
from daemon.logs.read import read_log
from daemon.model import Equilibrium, PlantParams, setpoint_from_spec
from daemon.rt.loop import ControlLoop
from daemon.rt.settings import LoopSettings
from daemon.service.client import request
from daemon.service.parts import build, ready_controller
from daemon.service.run import WORK_THREADS, Service
from daemon.service.settings import load_settings
from drivers.fmu import make

P = PlantParams()
#: more distinct set points than the memo holds, so that its bound is exercised
N_SETPOINTS = MEMO_DESIGNS + 8


def spec_of(i: int) -> str:
    return f"H1={0.081 + 0.002 * i:.3f}"


def controller(name: str, settings: AdpSettings, estimator: str) -> Controller:
    est = load_section(EstimatorSettings, {"kind": estimator}, "estimator")
    return with_estimator(AdpController(name, settings, P), est, P, 0.01, 0.34, DesignMode.NOW)


def cycles(cl: ControlLoop, n: int) -> None:
    for _ in range(n):
        cl.cycle(0.0)
        cl.tick += 1


def switch(cl: ControlLoop, ref: Equilibrium, spec: str) -> int:
    """What the control socket does: prepare, submit, and the cycle that applies it."""
    applied: list[int] = []
    cl.controller.prepare(ref)
    cl.submit_setpoint(ref, spec, applied.append)
    cycles(cl, 5)
    assert len(applied) == 1
    return applied[0]


@pytest.mark.parametrize("estimator", ["none", "ekf"])
def test_many_setpoints_leave_one_design_served_and_a_bounded_memo(
    fmu_path: Path, tmp_path: Path, estimator: str
) -> None:
    s = AdpSettings(levels=4, cache_dir=str(tmp_path / "designs"))
    design.clear_memory_cache()
    schedule = [(0.0, setpoint_from_spec("H1=0.10", P)), (0.2, setpoint_from_spec("H3=0.20", P))]
    ctl = controller("ADP-1", s, estimator)
    ready_controller(ctl, [ref for _, ref in schedule])
    drv = make({"fmu": str(fmu_path), "h0": [0.1, 0.09, 0.08]}, P)
    drv.period = 0.01
    drv.open()
    sink = Sink()
    cl = ControlLoop(
        drv, ctl, P, LoopSettings(fast=True), schedule, sink.record, sink.event, duration=None
    )
    try:
        cycles(cl, 30)  # past the schedule's second entry
        refs = [setpoint_from_spec(spec_of(i), P) for i in range(N_SETPOINTS)]
        for i, ref in enumerate(refs):
            switch(cl, ref, spec_of(i))
            assert ctl.is_prepared(ref)
        # only the set point in force is served; the schedule and every other one are released
        assert [r for r in [*(eq for _, eq in schedule), *refs] if ctl.is_prepared(r)] == [refs[-1]]
        assert cl.schedule == [(0.0, refs[-1])]
        assert len(design._memo) == MEMO_DESIGNS  # N_SETPOINTS + 2 designs were made
        # a set point used again, long evicted from the memo, is prepared again: the same design
        again = refs[0]
        assert design.design_key(P, again, s) not in design._memo
        k = switch(cl, again, spec_of(0))
        assert ctl.is_prepared(again) and not ctl.is_prepared(refs[-1])
        fresh = compute_design(P, again, s)
        assert ctl.design_key(again) == fresh.key
        inner = getattr(ctl, "inner", ctl)
        assert isinstance(inner, AdpController)
        assert np.array_equal(inner.design(again).P, fresh.P)
        assert all(r["h_ref"] == list(again.h) and r["u_cmd"] is not None for r in sink.steps[k:])
        keys = [e["design_key"] for e in sink.events if e.get("spec") == spec_of(0)]
        assert keys == [fresh.key, fresh.key]
        swap_after_pruning(cl, sink, controller("ADP-2", s, estimator), refs[1])
    finally:
        drv.close()


def swap_after_pruning(cl: ControlLoop, sink: Sink, new: Controller, then: Equilibrium) -> None:
    """A controller swap, made ready for the set point in force as the socket does, then one
    more set point: the swapped-in controller serves, and releases what it replaces too."""
    old = cl.ref
    ready_controller(new, list(dict.fromkeys([cl.ref, *(r for _, r in cl.schedule)])))
    swapped: list[int] = []
    cl.submit_controller(new, swapped.append)
    cycles(cl, 20)
    assert len(swapped) == 1
    after = sink.steps[swapped[0] :]
    assert {r["controller"] for r in after} == {new.name}
    assert all(r["u_cmd"] is not None and np.isfinite(r["u"]) for r in after)
    switch(cl, then, "next")
    assert new.is_prepared(then) and not new.is_prepared(old)


def test_a_setpoint_brought_back_in_the_same_cycle_stays_served(
    fmu_path: Path, tmp_path: Path
) -> None:
    # B replaces A, and A replaces B, in one cycle: A is in force at its end and must stay
    s = AdpSettings(levels=4, cache_dir=str(tmp_path / "designs"))
    a, b = setpoint_from_spec("H1=0.10", P), setpoint_from_spec("H1=0.12", P)
    ctl = controller("ADP-1", s, "none")
    ready_controller(ctl, [a, b])
    drv = make({"fmu": str(fmu_path)}, P)
    drv.period = 0.01
    drv.open()
    sink = Sink()
    cl = ControlLoop(drv, ctl, P, LoopSettings(fast=True), [(0.0, a)], sink.record, sink.event)
    try:
        cycles(cl, 3)
        cl.submit_setpoint(b, "H1=0.12")
        cl.submit_setpoint(a, "H1=0.10")
        cycles(cl, 3)
    finally:
        drv.close()
    assert ctl.is_prepared(a) and not ctl.is_prepared(b)
    assert [r["h_ref"] == list(a.h) and r["u_cmd"] is not None for r in sink.steps] == [True] * 6


def test_the_memo_keeps_the_most_recently_used_designs(tmp_path: Path) -> None:
    s = AdpSettings(levels=4, cache_dir=str(tmp_path / "designs"))
    design.clear_memory_cache()
    refs = [setpoint_from_spec(spec_of(i), P) for i in range(MEMO_DESIGNS + 1)]
    first = design.get_design(P, refs[0], s)
    for ref in refs[1:MEMO_DESIGNS]:
        design.get_design(P, ref, s)
    assert design.get_design(P, refs[0], s) is first  # used again: now the most recent
    design.get_design(P, refs[MEMO_DESIGNS], s)  # one more: the least recent (refs[1]) goes
    keys = [design.design_key(P, ref, s) for ref in refs]
    assert list(design._memo) == [*keys[2:MEMO_DESIGNS], keys[0], keys[MEMO_DESIGNS]]
    assert design.get_design(P, refs[1], s).key == keys[1]  # from the directory cache
    assert len(design._memo) == MEMO_DESIGNS and not set(keys) & set(design._key_locks)


def read_events(path: Path) -> list[dict[str, Any]]:
    with open(path, "rb") as fh:
        return [
            json.loads(m.data)
            for _, ch, m in make_reader(fh).iter_messages(log_time_order=False)
            if ch.topic != "/tank/step"
        ]


@pytest.mark.slow
def test_a_daemon_through_many_setpoints_and_a_swap_replays_ok(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the real daemon, its loop in a process of its own: each set point is designed by the
    # service and sent as data; both sides forget the replaced ones, so a set point asked for
    # again must be prepared and sent again for the loop to serve it
    from daemon.cli import main as cli_main

    specs = [spec_of(i) for i in range(12)] + [spec_of(0), spec_of(5)]
    env = {"TANKD_DESIGN_CACHE": str(tmp_path / "designs")}
    config = "[controller.adp]\nlevels = 4\n"
    with Daemon(
        tmp_path, "--duration", "0", "--scenario", "S1", controller="ADP-1", env=env, config=config
    ) as d:
        for spec in specs:
            reply = request(d.sock, {"cmd": "setpoint", "spec": spec}, timeout=60)
            assert reply["ok"], reply
            d.wait_k(reply["applied_k"] + 3)
        swap = request(d.sock, {"cmd": "controller", "name": "ADP-2"}, timeout=60)
        assert swap["ok"], swap
        d.wait_k(swap["applied_k"] + 10)
        reply = request(d.sock, {"cmd": "setpoint", "spec": spec_of(1)}, timeout=60)
        assert reply["ok"], reply
        d.wait_k(reply["applied_k"] + 10)
        assert d.status()["controller"] == "ADP-2"
        code, _, err = d.stop()
    assert code == 0, err
    (path,) = sorted((tmp_path / "logs").glob("*.mcap"))
    applied = [
        e["spec"]
        for e in read_events(path)
        if e["kind"] == "setpoint" and e.get("phase") == "applied" and e["spec"] != "schedule"
    ]
    assert applied == [*specs, spec_of(1)]
    assert cli_main(["replay", str(path), "--verify", "--json"]) == 0
    v = json.loads(capsys.readouterr().out)["verify"]
    # every commanded step of the log is compared (how many, the host's pace decides: at least
    # the cycles waited for above)
    commanded = sum(1 for r in read_log(path).steps if r.get("u_cmd") is not None)
    assert commanded >= 3 * len(specs) + 20
    assert v["ok"] is True and v["max_abs_diff_v"] == 0.0 and v["steps_compared"] == commanded


def service_copy(service: Service) -> Controller:
    """The service's copy of the loop's controller (on which it prepares the set points)."""
    loop = service.loop
    assert loop is not None
    return loop.controller


def client(service: Service, sock: Path, specs: list[str], failures: list[BaseException]) -> None:
    """The operator: set points and a swap over the real socket, checking after each what the
    service's copy of the controller still serves; then a stop."""
    try:
        deadline = time.monotonic() + 60
        while not (sock.exists() and request(sock, {"cmd": "status"})["k"] > 0):
            assert time.monotonic() < deadline, "the service did not start"
            time.sleep(0.05)
        served: list[Equilibrium] = []
        for spec in specs:
            assert request(sock, {"cmd": "setpoint", "spec": spec}, timeout=60)["ok"]
            served.append(setpoint_from_spec(spec, P))
            ctl = service_copy(service)
            assert [r for r in served if ctl.is_prepared(r)] == [served[-1]], spec
        assert request(sock, {"cmd": "controller", "name": "ADP-2"}, timeout=60)["ok"]
        assert request(sock, {"cmd": "setpoint", "spec": specs[0]}, timeout=60)["ok"]
        ctl = service_copy(service)
        assert ctl.name == "ADP-2" and ctl.is_prepared(served[0])
        assert not ctl.is_prepared(served[-1])
    except BaseException as exc:  # re-raised by the test, on its own thread
        failures.append(exc)
    finally:
        if sock.exists():
            request(sock, {"cmd": "stop"})


@pytest.mark.slow
def test_the_service_forgets_what_it_sent_the_loop_process(tmp_path: Path) -> None:
    cfg = tmp_path / "tankd.toml"
    sock = tmp_path / "s.sock"
    cfg.write_text(
        f'[service]\nsocket = "{sock}"\nstatus_line = "off"\nnotify = false\n'
        f'[recorder]\ndir = "{tmp_path / "logs"}"\n'
        f'[controller.adp]\nlevels = 4\ncache_dir = "{tmp_path / "designs"}"\n'
    )
    args = argparse.Namespace(config=cfg, controller="ADP-1", duration=0, fast=False)
    settings = load_settings(args)
    assert settings.loop.in_child
    service = Service(settings, *build(settings))
    failures: list[BaseException] = []
    specs = [spec_of(i) for i in range(10)]
    operator = threading.Thread(target=client, args=(service, sock, specs, failures))
    operator.start()
    code, _ = asyncio.run(service.run())
    operator.join()
    if failures:
        raise failures[0]
    assert code == 0


def test_set_points_asked_for_at_once_start_no_thread_each(tmp_path: Path) -> None:
    # each request's equilibrium and design run on the service's work pool: requests that
    # come together queue there, and the service's threads (a stack and a heap each) grow
    # by the pool's size at most, however many come
    specs = [spec_of(i) for i in range(8)]
    config = "[controller.adp]\nlevels = 4\n[service]\nrequest_burst = 20\n"
    env = {"TANKD_DESIGN_CACHE": str(tmp_path / "designs")}
    with Daemon(tmp_path, "--duration", "0", controller="ADP-1", env=env, config=config) as d:
        assert d.proc is not None
        threads = Path(f"/proc/{d.proc.pid}/task")
        at_start = len(list(threads.iterdir()))
        go = threading.Barrier(len(specs))
        replies: list[dict[str, Any]] = []

        def ask(spec: str) -> None:
            go.wait()
            replies.append(request(d.sock, {"cmd": "setpoint", "spec": spec}, timeout=120))

        clients = [threading.Thread(target=ask, args=(spec,)) for spec in specs]
        for c in clients:
            c.start()
        for c in clients:
            c.join()
        # a pool's threads live until it is shut down: every one it started is still here
        after = len(list(threads.iterdir()))
        code, _, err = d.stop()
    assert code == 0, err
    assert len(replies) == len(specs) and all(r["ok"] for r in replies), replies
    assert after - at_start <= WORK_THREADS, (at_start, after)
