"""`replica users`: accounts in the database, passwords from standard input."""

from __future__ import annotations

import subprocess
import sys

from server.accounts import Accounts
from server.store import Store
from tests.server.conftest import REPO


def users(data_dir, *args, stdin=""):
    cmd = [sys.executable, "-m", "server.cli", "users", "--data-dir", str(data_dir), *args]
    return subprocess.run(cmd, input=stdin, text=True, capture_output=True, cwd=REPO, timeout=60)


def test_add_list_set_role_remove(tmp_path):
    data = tmp_path / "data"
    r = users(data, "add", "olga", "--role", "operator", stdin="correct horse battery\n")
    assert r.returncode == 0 and "olga" in r.stdout, r.stderr
    r = users(data, "list")
    assert r.stdout.splitlines() == ["admin\tadmin\ttoken only", "olga\toperator\tpassword"]
    assert users(data, "set-role", "olga", "observer").returncode == 0
    store = Store(data / "replica.sqlite3").open()
    try:
        accounts = Accounts(store)
        assert accounts.get("olga").role == "observer"
        assert accounts.check_login("olga", "correct horse battery") is not None
        assert accounts.check_login("olga", "correct horse batterz") is None
    finally:
        store.close()
    assert users(data, "remove", "olga").returncode == 0
    assert "olga" not in users(data, "list").stdout


def test_bad_input_is_one_clear_line_and_exit_2(tmp_path):
    data = tmp_path / "data"
    for args, stdin, says in (
        (("add", "olga", "--role", "operator"), "short\n", "password: must be 8"),
        (("add", "olga", "--role", "operator"), "", "password: expected it on standard input"),
        (("add", "bad name", "--role", "operator"), "correct horse\n", "name: must be"),
        (("set-role", "nobody", "admin"), "", "account 'nobody' does not exist"),
        (("remove", "nobody"), "", "account 'nobody' does not exist"),
    ):
        r = users(data, *args, stdin=stdin)
        assert r.returncode == 2, (args, r.stderr)
        assert r.stderr.startswith("replica: error: ") and says in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    users(data, "add", "olga", "--role", "operator", stdin="correct horse\n")
    r = users(data, "add", "olga", "--role", "admin", stdin="correct horse\n")
    assert r.returncode == 2 and "already exists" in r.stderr
