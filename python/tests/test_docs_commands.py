"""Every command docs/RESULTS.md gives to reproduce a claim names things that exist: each
`maniflow` subcommand and flag is in that subcommand's --help, each script and Python module
exists and reads the environment variables the command sets, each cargo test target exists.
(Running them all takes hours; this catches the commands that drift from the code.)"""
import re
import shlex
import subprocess
import sys
from pathlib import Path

from test_rust_server import maniflow_bin

ROOT = Path(__file__).resolve().parents[2]


def commands(md: Path) -> list:
    """The shell commands in the fenced code blocks of `md`, continuation lines joined,
    comments and trailing `&` dropped."""
    out, block, buf = [], False, ""
    for line in md.read_text().splitlines():
        if line.startswith("```"):
            block = not block
            continue
        if not block:
            continue
        line = re.sub(r"\s+#.*$", "", line)
        buf += " " + line.rstrip("\\").strip()
        if not line.rstrip().endswith("\\"):
            out.append(buf.strip().rstrip("&").strip())
            buf = ""
    return [c for c in out if c]


def help_text(*args: str) -> str:
    r = subprocess.run(args, capture_output=True, text=True)
    assert r.returncode == 0, f"{' '.join(args)} failed: {r.stderr}"
    return r.stdout


def check_maniflow(words: list, bin: str):
    sub = [w for w in words if not w.startswith("-")][:2]
    help_top = help_text(bin, sub[0], "--help")
    if "Commands:" in help_top and len(sub) > 1:  # e.g. `text-encoder install`
        help_sub, name = help_text(bin, sub[0], sub[1], "--help"), " ".join(sub)
    else:
        help_sub, name = help_top, sub[0]
    for flag in [w.split("=")[0] for w in words if w.startswith("--")]:
        assert re.search(rf"{re.escape(flag)}\b", help_sub), f"`maniflow {name}` has no {flag}"


def check_script(env: dict, words: list):
    path = ROOT / words[0]
    assert path.is_file(), f"{words[0]} does not exist"
    text = path.read_text()
    for var in env:
        assert re.search(rf"\b{var}\b", text), f"{words[0]} does not read {var}"


def test_every_results_command_names_what_exists():
    bin = maniflow_bin()
    cmds = commands(ROOT / "docs" / "RESULTS.md")
    assert len(cmds) >= 15, cmds
    checked = 0
    for c in cmds:
        words = shlex.split(c)
        env = {}
        while words and re.match(r"^[A-Z_]+=", words[0]):
            k, v = words.pop(0).split("=", 1)
            env[k] = v
        if words[:2] == ["cd", "fuzz"]:
            # `cd fuzz && cargo +nightly fuzz run ... TARGET`: the fuzz target exists.
            after = words[words.index("run") + 1:]
            assert any((ROOT / "fuzz" / "fuzz_targets" / f"{w}.rs").is_file() for w in after), c
        elif words[0] == "cargo" and "--test" in words:
            crate, test = words[words.index("-p") + 1], words[words.index("--test") + 1]
            assert (ROOT / "crates" / crate / "tests" / f"{test}.rs").is_file(), c
        elif words[0] == "cargo" and "--" in words:
            check_maniflow(words[words.index("--") + 1:], bin)
        elif words[0] == "maniflow":
            check_maniflow(words[1:], bin)
        elif words[0].endswith("python") or words[0].startswith("python"):
            if words[1] == "-m":
                mod = words[2]
                assert (ROOT / "python" / Path(*mod.split(".")).with_suffix(".py")).is_file(), mod
                h = subprocess.run([sys.executable, "-m", mod, "--help"], capture_output=True,
                                   text=True, cwd=ROOT / "python").stdout
                for flag in [w for w in words[3:] if w.startswith("--")]:
                    assert flag in h, f"{mod} has no {flag}"
            else:
                assert (ROOT / words[1]).is_file(), words[1]
        elif "side_by_side.sh" in words[0]:
            text = (ROOT / words[0]).read_text()
            for flag in [w for w in words[1:] if w.startswith("--")]:
                assert f"{flag})" in text, f"side_by_side.sh has no {flag}"
            for var in env:
                assert var in text, var
        else:
            check_script(env, words)
        checked += 1
    assert checked == len(cmds)


def test_a_drifted_command_is_caught(tmp_path):
    """The checks fail on a flag the CLI does not have and a script that does not exist."""
    bin = maniflow_bin()
    try:
        check_maniflow(["eval", "--checkpoint", "X", "--no-such-flag", "1"], bin)
        raise RuntimeError("a missing flag passed")
    except AssertionError as e:
        assert "--no-such-flag" in str(e)
    try:
        check_script({"SEEDS": "0"}, ["scripts/no_such_table.sh"])
        raise RuntimeError("a missing script passed")
    except AssertionError as e:
        assert "does not exist" in str(e)
