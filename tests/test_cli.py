import subprocess
import sys

from server.cli import BENCHES, COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    for name in [*COMMANDS, "bench"]:
        assert name in out


def test_bench_help_lists_every_suite(capsys):
    try:
        main(["bench", "--help"])
    except SystemExit as exc:
        assert exc.code == 0
    out = capsys.readouterr().out
    for name in BENCHES:
        assert name in out


def test_unknown_command_fails_with_usage():
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "frobnicate"], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "invalid choice" in proc.stderr
