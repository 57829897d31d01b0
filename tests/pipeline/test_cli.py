import subprocess
import sys

import pytest

from pipeline.cli import build_parser, main


def test_help_lists_existing_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for name in ("demo", "info"):
        assert name in out


def test_no_command_prints_help(capsys):
    assert main([]) == 0
    assert "usage: eprecon" in capsys.readouterr().out


def test_unknown_command_fails():
    with pytest.raises(SystemExit) as exc:
        main(["no-such-command"])
    assert exc.value.code == 2


def test_demo_without_weights_is_one_line(capsys, monkeypatch, tmp_path):
    import pipeline.run

    missing = tmp_path / "weights" / "eprecon_cpu.safetensors"
    monkeypatch.setattr(pipeline.run, "shipped_checkpoint", lambda: missing)
    code = main(["demo", "--out", str(tmp_path / "demo")])
    assert code != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(missing) in err


def test_info_runs(capsys):
    assert main(["info", "--threads", "1"]) == 0
    assert "torch" in capsys.readouterr().out


def test_console_script_entry_point():
    # The installed `eprecon` script and `python -m pipeline.cli` agree.
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert out == build_parser().format_help()
