"""The README is the front door: its test command is the one CI runs, and every flow it names exists."""
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_commands():
    return re.findall(r"```bash\n(.*?)\n```", (ROOT / "README.md").read_text(), re.S)


def test_ci_runs_the_readme_test_command():
    test_cmd = next(c for c in readme_commands() if "pytest" in c)
    assert test_cmd.strip() in (ROOT / ".ci" / "run").read_text()


def test_every_flow_the_readme_names_exists():
    flows = set(re.findall(r"flows/(\w+)\.py", (ROOT / "README.md").read_text()))
    assert "grid_sweep" in flows
    for name in flows:
        assert (ROOT / "flows" / f"{name}.py").exists(), name
