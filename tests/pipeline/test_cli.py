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
    import pipeline.demo

    missing = tmp_path / "weights" / "eprecon_cpu.safetensors"
    monkeypatch.setattr(pipeline.demo, "shipped_checkpoint", lambda: missing)
    code = main(["demo", "--out", str(tmp_path / "demo")])
    assert code != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(missing) in err


def test_info_says_what_the_machine_is(capsys):
    assert main(["info", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "torch" in out and "cpu: " in out and "vector extensions: " in out
    assert "math: BLAS " in out
    fp32 = float(out.split("fp32 ")[1].split(" GFLOP/s")[0])
    assert fp32 > 0.1
    import torch

    if torch.backends.mkldnn.is_available():  # fp32 through oneDNN beside the BLAS's
        onednn = float(out.split("(torch.mm, the BLAS), ")[1].split(" GFLOP/s (oneDNN)")[0])
        assert onednn > 0.1


def test_config_show_prints_the_resolved_config(capsys, tmp_path):
    import json

    from eprecon.model.network import EPRecon, ModelConfig
    from eprecon.model.presets import get_preset
    from pipeline.run import shipped_checkpoint

    def shown(*argv):
        code = main(["config", "show", *argv])
        out = capsys.readouterr().out
        assert code == 0
        data = json.loads(out)
        assert out == json.dumps(data, indent=2, sort_keys=True) + "\n"
        return ModelConfig.from_dict(data, complete=True)

    tiny = get_preset("tiny")
    got = shown("--preset", "tiny")
    assert got == tiny.resolved() and got.recon.child_thresholds == (0.0, 0.0)
    assert tiny.recon.child_thresholds is None
    # Without a flag: the shipped weights' config.
    from eprecon.model.checkpoint import read_checkpoint, save_checkpoint

    assert shown() == read_checkpoint(shipped_checkpoint()).config.resolved()
    assert shown().name == "cpu"
    path = save_checkpoint(tmp_path / "t.safetensors", EPRecon(tiny), tiny)
    assert shown("--checkpoint", str(path)) == tiny.resolved()
    # Bad input: one line, exit 2.
    (tmp_path / "bad.safetensors").write_bytes(b"not a checkpoint")
    for argv, says in ((["--preset", "huge"], "unknown --preset 'huge'"),
                       (["--checkpoint", str(tmp_path / "bad.safetensors")], "bad.safetensors"),
                       (["--checkpoint", str(tmp_path / "none.safetensors")], "no such"),
                       (["--preset", "tiny", "--checkpoint", str(path)], "not both")):
        assert main(["config", "show", *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and says in err, err
    assert main(["config"]) == 2
    assert "show" in capsys.readouterr().err


def test_console_script_entry_point():
    # The installed `eprecon` script and `python -m pipeline.cli` agree.
    out = subprocess.run([sys.executable, "-m", "pipeline.cli", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert out == build_parser().format_help()
