"""House rules checked on the source itself: no function in nerfvol/ over 60 code lines.

A function's code lines are the lines from its ``def`` to its end that hold code: blank lines,
comment-only lines and docstrings (of the function and of anything nested in it) do not
count; a nested function's lines count towards the function around it as well.
"""

from __future__ import annotations

import ast
import io
import tokenize
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "nerfvol"
LIMIT = 60


def _code_lines(source: str) -> set[int]:
    """Line numbers holding at least one token of code (not a comment, not only layout)."""
    layout = {tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT}
    lines = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type not in layout and tok.type != tokenize.ENDMARKER:
            lines.update(range(tok.start[0], tok.end[0] + 1))
    return lines


def _docstring_lines(tree: ast.AST) -> set[int]:
    out = set()
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(body, list) and body and isinstance(body[0], ast.Expr):
            value = body[0].value
            if isinstance(value, ast.Constant) and isinstance(value.value, str):
                out.update(range(body[0].lineno, body[0].end_lineno + 1))
    return out


def function_lengths(path: Path) -> dict[str, int]:
    """``{"qualified.name": code lines}`` for every function (and method) in ``path``."""
    source = path.read_text()
    tree = ast.parse(source)
    code = _code_lines(source) - _docstring_lines(tree)
    out = {}

    def visit(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                name = prefix + child.name
                out[name] = len(code & set(range(child.lineno, child.end_lineno + 1)))
                visit(child, name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(tree, "")
    return out


def test_the_counter_counts_code_lines_only():
    src = 'def f(x):\n    """Doc\n    string."""\n    # a comment\n\n    y = (x +\n         1)\n    return y\n'
    tree = ast.parse(src)
    code = _code_lines(src) - _docstring_lines(tree)
    assert sorted(code) == [1, 6, 7, 8]


def test_no_function_in_nerfvol_is_over_60_code_lines():
    too_long = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        for name, n in function_lengths(path).items():
            if n > LIMIT:
                too_long[f"{rel}:{name}"] = n
    assert not too_long, f"functions over {LIMIT} code lines (split them): {too_long}"
