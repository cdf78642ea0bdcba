"""hw_docs/cli.md §2 lists every exit code of the command line once, and the code uses exactly those."""
import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "hw_docs" / "cli.md"


def documented() -> list[int]:
    text = DOC.read_text()
    table = text.split("<!-- exit-codes -->")[1].split("<!-- end exit-codes -->")[0]
    return [int(m[1]) for m in re.finditer(r"^\| (\d+) \|", table, re.M)]


def used() -> set[int]:
    """Every exit status the CLI can return: EXIT_* constants, literal codes given to CliError / click exceptions /
    sys.exit, and main's own (130 for an interruption)."""
    codes = set()
    for path in (ROOT / "mifly" / "cli").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant) and isinstance(node.value.value,
                                                                                                     int):
                if any(isinstance(t, ast.Name) and t.id.startswith("EXIT_") for t in node.targets):
                    codes.add(node.value.value)
            if isinstance(node, ast.Call):
                name = getattr(node.func, "id", getattr(node.func, "attr", ""))
                if name in ("CliError", "exit") and len(node.args) >= (2 if name == "CliError" else 1):
                    arg = node.args[-1]
                    if isinstance(arg, ast.Constant) and isinstance(arg.value, int):
                        codes.add(arg.value)
            if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "code" for t in node.targets) \
                    and isinstance(node.value, ast.Constant) and isinstance(node.value.value, int):
                codes.add(node.value.value)
    return codes | {0, 1, 2}   # done; the fallback for an unexpected exception; click's usage errors


def test_every_code_is_listed_once():
    doc = documented()
    assert len(doc) == len(set(doc)), f"listed twice: {sorted(c for c in doc if doc.count(c) > 1)}"
    assert doc == sorted(doc)


def test_the_table_matches_the_code():
    doc, code = set(documented()), used()
    assert code - doc == set(), f"exit codes used but not documented in hw_docs/cli.md §2: {sorted(code - doc)}"
    assert doc - code == set(), f"exit codes documented but never used: {sorted(doc - code)}"
