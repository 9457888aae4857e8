"""README.md promises what CI does: .ci/run runs the README's install and test commands."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def block_after(heading: str) -> list[str]:
    readme = (ROOT / "README.md").read_text()
    match = re.search(rf"^## {heading}\n.*?```\n(.*?)```", readme, flags=re.S | re.M)
    assert match, f"README.md has no code block under '## {heading}'"
    return [line for line in match.group(1).splitlines() if line.strip()]


def test_ci_runs_the_readme_install_and_test_commands_in_order():
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()]
    commands = [line for line in ci if line and not line.startswith("#")]
    expected = block_after("Install") + block_after("Test")
    positions = [commands.index(line) for line in expected]  # ValueError: a command is missing
    assert positions == sorted(positions)
