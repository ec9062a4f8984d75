"""`lab --help`, `lab VERB --help` and `lab --version` import no more than they need: checked on
the modules a fresh interpreter holds afterwards, not on a timing."""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import services
from ops.cli import COMMANDS, build_parser

# Prints what `lab ARGS` printed and every module it imported, as one JSON object.
PROBE = """
import contextlib, io, json, sys
from ops.cli import main
out = io.StringIO()
with contextlib.redirect_stdout(out):
    try:
        code = main(sys.argv[1:])
    except SystemExit as exc:
        code = exc.code
print(json.dumps({"code": code, "out": out.getvalue(), "modules": sorted(sys.modules)}))
"""
COMMAND_MODULES = {module for module, _help in COMMANDS.values()}
HEAVY = ("zenoh", "numpy", "scipy", "matplotlib")  # what made `lab --help` take seconds
# The modules a fresh interpreter holds once one command module has defined its commands.
DEFINE = """
import argparse, importlib, json, sys
importlib.import_module(sys.argv[1]).add_parser(argparse.ArgumentParser().add_subparsers())
print(json.dumps(sorted(sys.modules)))
"""


def heavy(modules: list[str]) -> list[str]:
    """The heavy packages and the bus layer among ``modules``."""
    return [m for m in modules if m.split(".")[0] in HEAVY or m.startswith("services.bus")]


def probe(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr
    return json.loads(out.stdout)


def test_lab_help_lists_every_command_and_imports_none():
    result = probe("--help")
    assert result["code"] == 0
    loaded = set(result["modules"])
    assert not loaded & COMMAND_MODULES, sorted(loaded & COMMAND_MODULES)
    assert not heavy(result["modules"]), heavy(result["modules"])
    for name, (_module, text) in COMMANDS.items():
        assert name in result["out"], name
        assert " ".join(text.split())[:40] in " ".join(result["out"].split()), name  # argparse wraps the help


def defining(module: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", DEFINE, module], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return set(json.loads(out.stdout))


def test_lab_verb_help_imports_only_that_verbs_module():
    """`lab VERB --help` holds no command module that defining VERB's commands does not import
    by itself (some share a helper: record uses params' NAME=VALUE parser, the benches
    ops.launcher's Stack)."""
    verbs = {}
    for name, (module, _text) in COMMANDS.items():
        verbs.setdefault(module, name)  # one verb per module
    with ThreadPoolExecutor(max_workers=4) as pool:
        helps = pool.map(lambda verb: probe(verb, "--help"), verbs.values())
        own = pool.map(defining, verbs)
        results = {verb: (result, deps) for verb, result, deps in zip(verbs.values(), helps, own)}
    for verb, (result, deps) in results.items():
        module = COMMANDS[verb][0]
        assert result["code"] == 0, verb
        assert result["out"].startswith(f"usage: lab {verb}"), verb
        others = set(result["modules"]) & COMMAND_MODULES - deps
        assert module in result["modules"] and not others, (verb, sorted(others))
    status = results["status"][0]
    assert not heavy(status["modules"]), heavy(status["modules"])
    assert COMMANDS["status"][1] in " ".join(status["out"].split())  # the one-line help heads the verb's help


def test_the_help_table_is_each_modules_own_help():
    """The table's help is what `lab --help` shows; each module's add_parser says it too."""
    sub = argparse.ArgumentParser().add_subparsers()
    for module in dict.fromkeys(m for m, _h in COMMANDS.values()):
        importlib.import_module(module).add_parser(sub)
    defined = {action.dest: action.help for action in sub._choices_actions}
    assert defined == {name: text for name, (_m, text) in COMMANDS.items()}


def test_version():
    result = probe("--version")
    assert result["code"] == 0 and result["out"] == f"clusterbus {services.__version__}\n"
    assert not set(result["modules"]) & COMMAND_MODULES


def test_an_unknown_or_missing_command_is_a_usage_error(capsys):
    for argv, words in ((["nosuch"], "invalid choice: 'nosuch'"), ([], "required: COMMAND")):
        try:
            build_parser(argv).parse_args(argv)
        except SystemExit as exc:
            assert exc.code == 2
        else:
            raise AssertionError(f"{argv} parsed")
        assert words in capsys.readouterr().err


def test_help_before_a_command_still_lists_every_command():
    """`lab --help status` prints the top-level help, so it lists every command; `lab status ...`
    defines only status (its error messages list no others)."""
    listing = build_parser(["--help", "status"])
    assert set(listing._subparsers._group_actions[0].choices) == set(COMMANDS)
    assert "report" in listing.format_help() and "one line per live service" in listing.format_help()
    assert set(build_parser(["status", "--json"])._subparsers._group_actions[0].choices) == {"status"}


def test_a_reader_that_has_gone_is_no_traceback():
    """`lab config | head`: the pipe closes under the command; it stops quietly."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        out = subprocess.run([sys.executable, "-m", "ops.cli", "config"], stdout=write_end, stderr=subprocess.PIPE,
                             text=True, timeout=60)
    finally:
        os.close(write_end)
    assert out.returncode == 141 and out.stderr == "", out.stderr
