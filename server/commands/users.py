"""`replica users add|list|remove|set-role|passwd`: the accounts in the replica database.

The password comes from a prompt (asked twice) on a terminal, else from the first line of
standard input (`printf '%s\\n' "$PW" | replica users add alice --role operator`).
"""

from __future__ import annotations

import argparse
import getpass
import sys
from pathlib import Path
from typing import Any

from server.errors import SettingsError

ROLES = ("observer", "operator", "admin")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data-dir", type=Path, help="database folder (default ./data)")
    parser.add_argument("--config", type=Path, help="TOML settings file")
    sub = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    add = sub.add_parser("add", help="add an account (asks for its password)")
    add.add_argument("name")
    add.add_argument("--role", choices=ROLES, required=True)
    sub.add_parser("list", help="list the accounts and their roles")
    remove = sub.add_parser("remove", help="remove an account (its tokens and sessions end)")
    remove.add_argument("name")
    role = sub.add_parser("set-role", help="change an account's role")
    role.add_argument("name")
    role.add_argument("role", choices=ROLES)
    passwd = sub.add_parser("passwd", help="set an account's password")
    passwd.add_argument("name")


def read_password(stdin: Any = None) -> str:
    stdin = sys.stdin if stdin is None else stdin
    if stdin.isatty():
        first = getpass.getpass("password: ")
        if getpass.getpass("again: ") != first:
            raise SettingsError("password: the two entries differ")
        return first
    line = stdin.readline()
    if not line:
        raise SettingsError("password: expected it on standard input (one line)")
    return line.rstrip("\r\n")


def run(args: argparse.Namespace) -> int:
    from server.accounts import Accounts, check_password
    from server.settings import load_settings
    from server.store import Store

    settings = load_settings(data_dir=args.data_dir, config=args.config)
    store = Store(settings.db_path).open()
    try:
        accounts = Accounts(store)
        accounts.ensure_bootstrap()
        if args.action == "add":
            password = check_password(read_password())
            account = accounts.add(args.name, args.role, password)
            print(f"replica: account '{account.name}' added ({account.role.value})")
        elif args.action == "list":
            for a in accounts.list():
                login = "password" if a.has_password else "token only"
                print(f"{a.name}\t{a.role.value}\t{login}")
        elif args.action == "remove":
            accounts.remove(args.name)
            print(f"replica: account '{args.name}' removed")
        elif args.action == "set-role":
            account = accounts.set_role(args.name, args.role)
            print(f"replica: account '{account.name}' is now {account.role.value}")
        elif args.action == "passwd":
            accounts.set_password(args.name, check_password(read_password()))
            print(f"replica: password of '{args.name}' set")
    finally:
        store.close()
    return 0
