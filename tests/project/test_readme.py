"""The README's Python example runs as written, and its set-up commands stay as documented."""

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[2] / "README.md"


def _blocks(lang):
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), flags=re.S)


@pytest.mark.slow
def test_readme_python_example_runs(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the example writes its mesh to the working directory
    blocks = _blocks("python")
    assert blocks, "README has no python example"
    exec(compile(blocks[0], str(README), "exec"), {"__name__": "readme"})
    assert "(20, 3) (20,)" in capsys.readouterr().out


def test_readme_first_screen_has_the_two_commands():
    first_screen = "\n".join(README.read_text().splitlines()[:30])
    commands = [b.strip() for b in re.findall(r"```bash\n(.*?)```", first_screen, flags=re.S)]
    assert len(commands) == 2
    assert all("\n" not in c for c in commands), "each command is one copy-pasteable line"
    assert commands[0].startswith("python3 -m venv") and commands[0].endswith("reddeform demo")
    assert commands[1].startswith("python3 -m venv") and commands[1].endswith("pytest")


@pytest.mark.slow
def test_readme_deform_on_a_generated_shape_runs(tmp_path, monkeypatch, capsys):
    """The README's `reddeform deform` walk-through: its script, then its command."""
    from reddeform_jax import cli

    monkeypatch.chdir(tmp_path)
    (block,) = [b for b in _blocks("bash") if "reddeform deform bar.obj" in b]
    script = re.search(r"<<'EOF'\n(.*?)\nEOF\n", block, flags=re.S).group(1)
    exec(compile(script, str(README), "exec"), {"__name__": "readme"})
    command = block.strip().splitlines()[-1].split()
    assert command[:2] == ["reddeform", "deform"]
    assert cli.main(command[1:]) == 0
    assert (tmp_path / "bar_lifted.obj").stat().st_size > 1000
    assert (tmp_path / "bar_lifted.png").stat().st_size > 1000
