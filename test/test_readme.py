"""The README keeps its promises: the two set-up commands first, every parameter documented."""

from pathlib import Path

from posegraph_ros.backend.config import Config

README = (Path(__file__).resolve().parent.parent / "README.md").read_text()


def test_readme_opens_with_the_two_commands():
    first_block = README.split("```", 2)[1]
    commands = [line.split("#")[0].strip() for line in first_block.splitlines()[1:] if line.strip()]
    assert commands == ["make demo", "make test"]


def test_every_parameter_is_documented():
    missing = [s.name for s in Config.parameter_specs() if f"`{s.name}`" not in README]
    assert missing == []
