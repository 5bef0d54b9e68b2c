"""The README's two fresh-machine commands stay true (CI runs the same test command), and it
stays an introduction of at most 250 lines."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    text = (ROOT / "README.md").read_text()
    block = text.split("```sh", 1)[1].split("```", 1)[0]
    return [
        line.strip()
        for line in block.splitlines()
        if line.strip() and not line.strip().startswith("#")
    ]


def test_readme_starts_with_two_commands() -> None:
    cmds = _commands()
    assert len(cmds) == 2
    assert "tankd run" in cmds[0] and "--scenario S1" in cmds[0]
    assert "pytest" in cmds[1]


def test_ci_runs_the_readme_test_command() -> None:
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert _commands()[1] in [line.strip() for line in ci]


def test_readme_is_short() -> None:
    # an introduction and a tour; the reference, the concepts and the figures live in docs/
    assert len((ROOT / "README.md").read_text().splitlines()) <= 250
