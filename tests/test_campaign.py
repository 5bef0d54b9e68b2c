"""Campaigns on a real Dask cluster: the same rows as the runs one after the other, a killed worker,
bad files.

The cluster is a real ``LocalCluster`` of two single-threaded worker processes; the
reference is the sequential path (the same runs in this process) and, for one run, a
hand replay through ``tankd run --fast`` with ``[driver.fmu.plant]``.
"""

from __future__ import annotations

import gc
import json
import os
import re
import signal
import socket
import subprocess
from pathlib import Path
from typing import Any

import pytest

from daemon import cli
from daemon.cluster import ClusterSettings, open_client
from daemon.model import PlantParams
from daemon.tools.campaign import Campaign, load_campaign
from daemon.tools.campaign_runs import run_on_cluster, run_sequential
from tests.hil import tankd

# every test here is slow; one worker runs this module: its fixtures
# (the sequential runs and the Dask cluster)
# are made once, not on each worker
pytestmark = [pytest.mark.slow, pytest.mark.xdist_group("campaign")]

#: a 6-run campaign of 20 s runs: two controllers, three drawn plants
CAMPAIGN = """
[campaign]
runs = 3
seed = 7
scenarios = ["S1"]
controllers = ["ADP-2", "ADP-1"]
estimators = ["none"]
plant = "fmu"
duration = 20.0
window_s = 5.0
[campaign.perturb]
kq = { rel_std = 0.03 }
C = { rel_std = 0.05 }
u0 = { abs_std = 0.01 }
"""


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows without ``wall_s`` and ``cpu_s``, the values that depend on where and when a run ran."""
    return [{k: v for k, v in r.items() if k not in ("wall_s", "cpu_s")} for r in rows]


@pytest.fixture(scope="module")
def campaign_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("campaign") / "c.toml"
    path.write_text(CAMPAIGN)
    return path


@pytest.fixture(scope="module")
def campaign(campaign_file: Path) -> Campaign:
    return load_campaign(campaign_file)


@pytest.fixture(scope="module")
def sequential(campaign: Campaign) -> list[dict[str, Any]]:
    return run_sequential(campaign)


@pytest.fixture(scope="module")
def client() -> Any:
    with open_client(ClusterSettings(workers=2, dashboard=""), announce=False) as c:
        yield c


def test_runs_are_the_product_and_draws_are_paired(
    campaign: Campaign, sequential: list[dict[str, Any]]
) -> None:
    assert [(r["index"], r["controller"], r["draw"]) for r in sequential] == [
        (i, c, j) for i, (c, j) in enumerate((c, j) for c in ("ADP-2", "ADP-1") for j in range(3))
    ]
    # the same three plants for both controllers, each unlike the nominal one
    assert [r["params"] for r in sequential[:3]] == [r["params"] for r in sequential[3:]]
    nominal = PlantParams().to_dict()
    for r in sequential[:3]:
        assert r["params"]["kq"] != nominal["kq"] and r["params"]["C"] != nominal["C"]
        assert r["params"]["a"] == nominal["a"]  # not perturbed
    # the plant shows in the result, and every run went the whole way
    assert len({r["ise"] for r in sequential[:3]}) == 3
    assert all(
        r["exit_code"] == 0 and r["steps"] == 2000 and r["estimator"] == "none" for r in sequential
    )


def test_a_run_keeps_the_heap_it_found_out_of_the_collectors_scans(campaign: Campaign) -> None:
    import argparse

    from daemon.service.settings import load_settings
    from daemon.tools.campaign_runs import fast_loop

    s = load_settings(argparse.Namespace(), data=campaign.tasks()[0].tables)
    frozen: list[int] = []
    steps = 0

    def record(rec: dict[str, Any]) -> bool:
        nonlocal steps
        steps += 1
        if steps % 50 == 1:  # the count walks the whole frozen heap: sampled, not every step
            frozen.append(gc.get_freeze_count())
        return True

    before = gc.get_freeze_count()
    with fast_loop(s, record, lambda *_a, **_k: True) as (loop, _):
        loop.run_fast()
    assert steps == 2000 and len(frozen) == 40  # 20 s at 100 Hz
    assert min(frozen) > before  # frozen from the first step to the last sampled
    assert gc.get_freeze_count() == before  # and the process given back as it was


def test_two_workers_give_the_sequential_rows(
    client: Any, campaign: Campaign, sequential: list[dict[str, Any]]
) -> None:
    assert len(client.scheduler_info()["workers"]) == 2
    rows = run_on_cluster(client, campaign)
    assert _strip(rows) == _strip(sequential)


def test_the_local_workers_do_not_sample_their_tasks(
    client: Any, campaign: Campaign, sequential: list[dict[str, Any]]
) -> None:
    """Dask's profiler is off on tankd's local cluster: a worker that ran a campaign's runs has
    taken no stack sample (with Dask's default, it takes one every 10 ms of a task)."""
    run_on_cluster(client, campaign)
    counts = client.run(lambda dask_worker: dask_worker.profile_recent["count"])
    assert len(counts) == 2 and set(counts.values()) == {0}


def test_the_local_clusters_servers_wake_seldom(client: Any) -> None:
    """tankd's workers and scheduler measure their ticks and poll memory every second and the
    system every 5 s (Dask's own: every 20, 100 and 500 ms), in the periodic callbacks the
    running servers have."""

    def periods(dask_worker: Any = None, dask_scheduler: Any = None) -> dict[str, float]:
        server = dask_worker or dask_scheduler
        return {k: pc.callback_time for k, pc in server.periodic_callbacks.items()}

    workers = client.run(periods)
    assert len(workers) == 2
    for cb in workers.values():
        assert (cb["tick"], cb["memory_monitor"], cb["monitor"]) == (1000, 1000, 5000)
    scheduler = client.run_on_scheduler(periods)
    assert (scheduler["tick"], scheduler["monitor"]) == (1000, 5000)


def test_the_worker_machines_config_is_the_local_clusters() -> None:
    """deploy/dask/tankd-worker.yaml gives a `dask worker` what tankd's local cluster gives its
    workers."""
    from dask.config import collect

    from daemon.cluster import worker_config

    root = Path(__file__).resolve().parents[1]
    config = collect([str(root / "deploy" / "dask")], env={})
    for key, value in worker_config(ClusterSettings()).items():
        node: Any = config
        for part in key.split("."):
            node = node[part]
        assert node == value, key
    unit = (root / "deploy" / "tankd-worker.service").read_text()
    assert "Environment=DASK_CONFIG=/opt/tankd/deploy/dask" in unit


def test_the_local_workers_keep_their_heap(client: Any) -> None:
    """glibc in tankd's workers keeps freed memory (Dask's default returns it at 64 kB)."""
    env = client.run(lambda: {k: os.environ.get(k) for k in ("MALLOC_TRIM_THRESHOLD_",)})
    assert len(env) == 2
    assert {v["MALLOC_TRIM_THRESHOLD_"] for v in env.values()} == {str(1 << 28)}


# the scheduler of ``client`` holds Dask's usual HTTP port: the second one takes another
@pytest.mark.filterwarnings("ignore:Port 8787 is already in use")
def test_a_local_cluster_without_tankds_config_has_dasks_own(client: Any) -> None:
    """``tankd_config=False`` (the benchmark's reference): the workers get Dask's configured
    environment, in which glibc returns freed memory at once, though a cluster with tankd's
    (``client``) was started in this process before."""
    import dask
    import distributed  # noqa: F401  (it adds its defaults to Dask's configuration)

    dasks = dask.config.get("distributed.nanny.pre-spawn-environ")["MALLOC_TRIM_THRESHOLD_"]
    settings = ClusterSettings(workers=1, dashboard="")
    with open_client(settings, announce=False, tankd_config=False) as c:
        env = c.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
    assert list(env.values()) == [str(dasks)] and dasks != 1 << 28
    assert len(client.run(os.getpid)) == 2  # tankd's cluster is still there


def test_a_killed_worker_loses_nothing(
    client: Any, campaign: Campaign, sequential: list[dict[str, Any]]
) -> None:
    pids = client.run(os.getpid)
    killed: list[str] = []

    class KillOnFirst:
        def update(self, done: int) -> None:
            if killed:
                return
            busy = [w for w, keys in client.processing().items() if keys]
            if busy:  # kill the process of a worker that is running a run
                killed.append(busy[0])
                os.kill(pids[busy[0]], signal.SIGKILL)

    rows = run_on_cluster(client, campaign, progress=KillOnFirst())  # type: ignore[arg-type]  # a stand-in progress bar that stops the cluster
    assert killed, "no worker was busy when the first run finished"
    assert _strip(rows) == _strip(sequential)
    client.wait_for_workers(2, timeout=120)
    assert killed[0] not in client.scheduler_info()["workers"]  # the nanny started a new process


def test_hand_replay_of_a_run_gives_its_ise(
    tmp_path: Path, sequential: list[dict[str, Any]]
) -> None:
    run = sequential[1]
    p = run["params"]
    body = "\n".join(f"{k} = {json.dumps(v)}" for k, v in p.items())
    cfg = tmp_path / "replay.toml"
    cfg.write_text(
        f'[controller]\nname = "{run["controller"]}"\n[estimator]\nkind = "none"\n'
        f"[driver.fmu.plant]\n{body}\n"
        f'[service]\nsocket = "{tmp_path / "s.sock"}"\nstatus_line = "off"\nnotify = false\n'
    )
    out = subprocess.run(
        tankd(
            "run", "--config", str(cfg), "--fast", "--duration", "20", "--log-dir", str(tmp_path)
        ),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    ise = float(re.search(r"ISE (\S+)", out.stdout).group(1))  # type: ignore[union-attr]  # a missing ISE line fails the test here
    assert ise == pytest.approx(run["ise"], rel=1e-4)  # the summary prints 5 digits


def test_cli_writes_json_csv_and_plot(
    tmp_path: Path, campaign_file: Path, sequential: list[dict[str, Any]]
) -> None:
    small = tmp_path / "c.toml"
    small.write_text(campaign_file.read_text().replace("runs = 3", "runs = 1"))
    out = tmp_path / "out.json"
    code = cli.main(
        [
            "campaign",
            str(small),
            "--workers",
            "1",
            "--json",
            str(out),
            "--csv",
            str(tmp_path / "o.csv"),
            "--plot",
            str(tmp_path / "o.png"),
            "--logs",
            str(tmp_path / "logs"),
        ]
    )
    assert code == 0
    data = json.loads(out.read_text())
    assert [r["index"] for r in data["runs"]] == [0, 1]
    # draw 0 of the same seed is the same plant and run as in the 3-draw campaign
    assert _strip([data["runs"][0]]) == [
        dict(_strip([sequential[0]])[0], log=data["runs"][0]["log"])
    ]
    assert set(data["runs"][0]["params"]) == set(PlantParams().to_dict())
    assert set(data["summary"]) == {"ADP-2", "ADP-1"}
    assert data["summary"]["ADP-2"]["worst"]["index"] == 0
    assert (tmp_path / "o.png").stat().st_size > 10_000
    lines = (tmp_path / "o.csv").read_text().splitlines()
    assert len(lines) == 3 and "C3" in lines[0].split(",")
    logs = sorted((tmp_path / "logs").rglob("*.mcap"))
    assert len(logs) == 2 and [str(p) for p in logs] == sorted(
        data["runs"][0]["log"] + data["runs"][1]["log"]
    )


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (("runs = 3", "runz = 3"), "campaign.runz"),
        (("kq = { rel_std = 0.03 }", "kqq = { rel_std = 0.03 }"), "campaign.perturb.kqq"),
        (
            ("kq = { rel_std = 0.03 }", "kq = { rel_std = 0.03, abs_std = 1e-6 }"),
            "campaign.perturb.kq",
        ),
        (('"ADP-1"]', '"ADP-9"]'), "campaign.controllers[1]"),
        (('plant = "fmu"', 'plant = "sim"'), "campaign.plant"),
        (("duration = 20.0", "duration = 0.0"), "campaign.duration"),
        (('scenarios = ["S1"]', 'scenarios = ["S7"]'), "campaign.scenarios[0]"),
        (("[campaign]", "[plnt]\n[campaign]"), "[plnt]"),
        (("[campaign]", "[loop]\nperiod = 5.0\n[campaign]"), "loop.period"),
        (("[campaign]\n", "[campaing]\n"), "[campaing]"),
    ],
)
def test_a_bad_campaign_file_exits_2_naming_the_key(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    edit: tuple[str, str],
    key: str,
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(CAMPAIGN.replace(*edit))
    assert cli.main(["campaign", str(path)]) == 2
    assert key in capsys.readouterr().err


def test_faults_are_for_the_fmu_plant(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(
        CAMPAIGN.replace('plant = "fmu"', 'plant = "model"').replace(
            "[campaign.perturb]",
            'faults = [{ name = "bias", faults = [{ kind = "bias", channel = 3, value = 0.002 }] '
            "}]\n"
            "[campaign.perturb]",
        )
    )
    assert cli.main(["campaign", str(path)]) == 2
    assert "campaign.faults" in capsys.readouterr().err


def test_an_unreachable_scheduler_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    path = tmp_path / "c.toml"
    path.write_text(CAMPAIGN + "[cluster]\ntimeout_s = 2.0\n")
    assert cli.main(["campaign", str(path), "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err
    assert "cluster.scheduler" in err and "dask scheduler" in err


def test_the_readme_campaign_file_is_valid(tmp_path: Path) -> None:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    block = (
        text.split("### Campaigns (`tankd campaign`)", 1)[1]
        .split("```toml", 1)[1]
        .split("```", 1)[0]
    )
    path = tmp_path / "readme.toml"
    path.write_text(block)
    runs = load_campaign(path).runs()
    # 1 scenario x 2 controllers x 2 estimators x 3 seeds x 1 fault case x (1 case + 200 draws)
    assert len(runs) == 2 * 2 * 3 * 201
    assert runs[0].case == "C3 low" and runs[1].draw == 0 and runs[-1].draw == 199
    assert {(r.controller, r.estimator, r.noise_seed, r.fault) for r in runs} == {
        (c, e, s, "H3 bias")
        for c in ("ADP-2", "NMPC-sqp")
        for e in ("none", "ekf")
        for s in (1, 2, 3)
    }
