"""`python -m services.console.passwd FILE NAME --role operator`: set a person's console
password in the password file (CONSOLE_PASSWORDS), asked twice at the terminal or read from
stdin (`--stdin`, one line); the file is rewritten atomically, readable by its owner only. A
running console takes the change at the person's next login.
"""

from __future__ import annotations

import argparse
import getpass
import sys
from pathlib import Path

import schemas
from services.console.auth import PasswordFileError, parse_passwords, password_line
from services.identity import PERSON_ROLES
from services.state_file import write_atomically

MIN_PASSWORD = 10


def set_password(path: Path, name: str, role: str, password: str) -> None:
    """Add ``name`` to the file at ``path``, or replace the line it has."""
    reserved = set(schemas.services()) | set(schemas.tools())
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    parse_passwords(text, reserved)  # refuse to rewrite a file that is already wrong
    parse_passwords(f"{name}:{role}:scrypt$1$1$1$AA$AA", reserved)  # the name and role, checked
    kept = [line for line in text.splitlines() if line.split(":", 1)[0].strip() != name]
    write_atomically(path, ("\n".join([*kept, password_line(name, role, password)]) + "\n").encode())


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.console.passwd", description=__doc__.split("\n\n")[0])
    p.add_argument("file", type=Path, help="the password file (CONSOLE_PASSWORDS)")
    p.add_argument("name", help="the person's login name")
    p.add_argument("--role", choices=PERSON_ROLES, default="viewer", help="what they may do (default viewer)")
    p.add_argument("--stdin", action="store_true", help="read the password from stdin instead of asking")
    args = p.parse_args(argv)
    if args.stdin:
        password = sys.stdin.readline().rstrip("\n")
    else:
        password = getpass.getpass(f"password for {args.name}: ")
        if getpass.getpass("again: ") != password:
            print("the two passwords differ", file=sys.stderr)
            return 1
    if len(password) < MIN_PASSWORD:
        print(f"a password of at least {MIN_PASSWORD} characters, please", file=sys.stderr)
        return 1
    try:
        set_password(args.file, args.name, args.role, password)
    except (PasswordFileError, OSError) as exc:
        print(f"{args.file}: {exc}", file=sys.stderr)
        return 1
    print(f"{args.name} ({args.role}) may log in to the console with that password")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
