"""The `pfleet` dispatcher: every subcommand resolves to a module with `main` and --help."""

from __future__ import annotations

import importlib
import subprocess
import sys

import pytest

import pfleet_cli


def test_usage_lists_every_command(capsys):
    assert pfleet_cli.main([]) == 0
    out = capsys.readouterr().out
    for name in pfleet_cli.COMMANDS:
        assert name in out


def test_unknown_command_is_an_error(capsys):
    assert pfleet_cli.main(["no-such-command"]) == 2
    assert "unknown command" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(pfleet_cli.COMMANDS))
def test_each_command_has_main_and_help(name):
    module = importlib.import_module(pfleet_cli.COMMANDS[name][0])
    assert callable(module.main)
    # --help through the installed entry point's code path, in a fresh interpreter.
    r = subprocess.run(
        [sys.executable, "-m", "pfleet_cli", name, "--help"],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert f"pfleet {name}" in r.stdout


LONG_RUNNING = ("agent", "base", "dropout", "evaluate", "generate", "loopback", "preflight",
                "replay", "vehicle-sim", "view")


def test_version_and_log_level_everywhere(capsys):
    assert pfleet_cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"pfleet {pfleet_cli.version()}"
    for name in LONG_RUNNING:  # --log-level means the same in every long-running command
        module = importlib.import_module(pfleet_cli.COMMANDS[name][0])
        with pytest.raises(SystemExit) as e:
            module.main(["--help"])
        assert e.value.code == 0
        assert "--log-level" in capsys.readouterr().out, name


def test_renamed_flags_keep_the_old_spelling_with_a_warning(capsys):
    from agent.preflight import build_parser as preflight
    from basestation.dropout import parse_args as dropout
    from sim.vehicle_sim import build_parser as vehicle_sim

    a = preflight().parse_args(["--config", "x.toml", "--listen", "2"])
    assert a.listen_for == 2.0
    assert "--listen is deprecated, use --listen-for" in capsys.readouterr().err
    assert preflight().parse_args(["--config", "x.toml"]).listen_for == 3.0
    a = vehicle_sim().parse_args(["--mavlink", "udpin:127.0.0.1:1", "--lat", "1", "--lon", "2",
                                  "--mode", "GUIDED"])
    assert a.start_mode == "GUIDED"
    assert "--mode is deprecated, use --start-mode" in capsys.readouterr().err
    assert dropout(["--for", "3", "--agents", "a1,a2"]).ids == "a1,a2"
    assert "--agents is deprecated, use --ids" in capsys.readouterr().err
    # `pfleet dropout --agents 2` used to address an agent named "2": now a clear error
    with pytest.raises(SystemExit) as e:
        dropout(["--for", "3", "--agents", "2"])
    assert e.value.code == 2 and "--ids takes agent ids" in capsys.readouterr().err


def test_bad_input_exits_2_and_ctrl_c_130(tmp_path, capsys, monkeypatch):
    assert pfleet_cli.main(["replay", str(tmp_path / "nothing"), "--out", str(tmp_path)]) == 2
    assert "pfleet replay:" in capsys.readouterr().err
    assert pfleet_cli.main(["evaluate", str(tmp_path), "--out", str(tmp_path)]) == 2
    assert pfleet_cli.main(["generate", "--mission", str(tmp_path / "no.toml"), "--duration",
                            "1", "--run-dir", str(tmp_path)]) == 2
    capsys.readouterr()

    def interrupted(argv):
        raise KeyboardInterrupt

    import sim.replay

    monkeypatch.setattr(sim.replay, "main", interrupted)
    assert pfleet_cli.main(["replay", "x"]) == 130
    assert "pfleet replay: interrupted" in capsys.readouterr().err


def test_an_output_path_that_cannot_be_written_is_named_not_a_traceback(tmp_path):
    run = tmp_path / "run"
    subprocess.run([sys.executable, "-m", "pfleet_cli", "generate", "--mission", "1",
                    "--duration", "3", "--inputs-only", "--run-dir", str(run)], check=True,
                   capture_output=True, timeout=60)
    blocked = tmp_path / "a-file"
    blocked.write_text("")  # a file where a directory must go
    for args in (["replay", str(run), "--out", str(blocked / "out")],
                 ["log", "export", "--csv", "--out", str(blocked / "csv"), str(run)]):
        r = subprocess.run([sys.executable, "-m", "pfleet_cli", *args], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 1, (args, r.stderr)
        assert f"pfleet {args[0]}: cannot use {blocked}" in r.stderr, r.stderr
        assert "Traceback" not in r.stderr, r.stderr
