"""The flags of ``tankd run`` declared with the keys they override, applied by the loader."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import pytest

from daemon.config import declaration
from daemon.estimation.estimator import EstimatorKind, EstimatorSettings
from daemon.logs.recorder_settings import RecorderSettings
from daemon.rt.settings import LoopSettings
from daemon.service.run import add_arguments
from daemon.service.settings import ServiceSettings, load_settings

RUN_TABLES = (ServiceSettings, LoopSettings, EstimatorSettings, RecorderSettings)


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_every_declared_flag_is_an_option_of_tankd_run() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    options = {o for action in parser._actions for o in action.option_strings}
    declared = {
        d.flag
        for cls in RUN_TABLES
        for f in dataclasses.fields(cls)
        if (d := declaration(f)) is not None and d.flag
    }
    assert declared and declared <= options, declared - options


@pytest.mark.parametrize(
    "argv, table, key, expected",
    [
        ((), "loop", "fast", True),  # a switch not given keeps the file's true
        (("--fast",), "loop", "fast", True),
        (("--duration", "0"), "service", "duration", 0.0),  # 0 is a value, not "not given"
        ((), "service", "duration", 7.0),
        (("--estimator", "none"), "estimator", "kind", EstimatorKind.NONE),
        ((), "estimator", "kind", EstimatorKind.LOWPASS),
    ],
)
def test_a_flag_overrides_the_file_only_when_given(
    tmp_path: Path, argv: tuple[str, ...], table: str, key: str, expected: object
) -> None:
    cfg = tmp_path / "tankd.toml"
    cfg.write_text(
        f'[loop]\nfast = true\n[service]\nduration = 7.0\nsocket = "{tmp_path / "s"}"\n'
        '[estimator]\nkind = "lowpass"\n'
    )
    settings = load_settings(_parse("--config", str(cfg), *argv))
    assert getattr(getattr(settings, table), key) == expected


def test_the_log_dir_flag_replaces_the_recorder_folder(tmp_path: Path) -> None:
    args = _parse("--log-dir", str(tmp_path / "elsewhere"), "--socket", str(tmp_path / "s"))
    assert load_settings(args).recorder.dir == tmp_path / "elsewhere"
