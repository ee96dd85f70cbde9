"""Size limits of the package's code, checked on every gsplatloc/**/*.py.

(a) no file over 500 lines; (b) no function over 80 lines; (c) at most 3 functions over 60
lines; (d) the method's options (every ``*Config`` dataclass defined under
gsplatloc/localize and gsplatloc/mapping) have at most 60 fields in total, a nested config
counting as one field of its parent (its own fields count under it); (e) no comment or
docstring cites the README. Each failure names the offenders.
"""
from __future__ import annotations

import ast
import dataclasses
import importlib
import io
import pkgutil
import tokenize
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "gsplatloc"
MAX_FILE_LINES = 500
MAX_FUNCTION_LINES = 80
LONG_FUNCTION_LINES = 60
MAX_LONG_FUNCTIONS = 3
MAX_CONFIG_FIELDS = 60
CONFIG_PACKAGES = ("gsplatloc.localize", "gsplatloc.mapping")


def _sources() -> list[tuple[str, str]]:
    """(path relative to the repository, text) of every .py file of the package."""
    return [(str(p.relative_to(PACKAGE.parent)), p.read_text()) for p in sorted(PACKAGE.rglob("*.py"))]


def _functions() -> list[tuple[str, int]]:
    """("path:line name", length in lines) of every function and method."""
    out = []
    for path, src in _sources():
        for node in ast.walk(ast.parse(src, path)):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                out.append((f"{path}:{node.lineno} {node.name}", node.end_lineno - node.lineno + 1))
    return out


def _listed(items) -> str:
    return "; ".join(items)


def test_no_file_over_the_line_limit():
    long_files = [f"{path} ({src.count(chr(10))} lines)" for path, src in _sources()
                  if src.count("\n") > MAX_FILE_LINES]
    assert not long_files, f"files over {MAX_FILE_LINES} lines: {_listed(long_files)}"


def test_no_function_over_the_line_limit():
    too_long = [f"{name} ({n} lines)" for name, n in _functions() if n > MAX_FUNCTION_LINES]
    assert not too_long, f"functions over {MAX_FUNCTION_LINES} lines: {_listed(too_long)}"


def test_few_long_functions():
    long_ones = [f"{name} ({n} lines)" for name, n in _functions() if n > LONG_FUNCTION_LINES]
    assert len(long_ones) <= MAX_LONG_FUNCTIONS, (
        f"{len(long_ones)} functions over {LONG_FUNCTION_LINES} lines (at most {MAX_LONG_FUNCTIONS}): "
        f"{_listed(long_ones)}")


def _config_classes() -> list[type]:
    """Every dataclass named ``*Config`` defined in a module of CONFIG_PACKAGES."""
    found: dict[str, type] = {}
    for pkg_name in CONFIG_PACKAGES:
        pkg = importlib.import_module(pkg_name)
        names = [pkg_name] + [m.name for m in pkgutil.walk_packages(pkg.__path__, pkg_name + ".")]
        for name in names:
            module = importlib.import_module(name)
            for obj in vars(module).values():
                if (isinstance(obj, type) and dataclasses.is_dataclass(obj) and obj.__name__.endswith("Config")
                        and obj.__module__.startswith(CONFIG_PACKAGES)):
                    found[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return [found[k] for k in sorted(found)]


def test_method_options_fit_the_field_budget():
    pytest.importorskip("torch")
    classes = _config_classes()
    assert classes, f"no *Config dataclass found under {', '.join(CONFIG_PACKAGES)}"
    counts = {f"{c.__module__}.{c.__qualname__}": len(dataclasses.fields(c)) for c in classes}
    total = sum(counts.values())
    assert total <= MAX_CONFIG_FIELDS, (
        f"the method's configs have {total} fields (at most {MAX_CONFIG_FIELDS}): "
        + _listed(f"{name} {n}" for name, n in counts.items()))


def _readme_citations(path: str, src: str) -> list[str]:
    """"path:line" of each comment or docstring of ``src`` that names the README (a
    string literal that is not a docstring, e.g. a file name being written, is fine)."""
    hits = []
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT and "README" in tok.string:
            hits.append(f"{path}:{tok.start[0]}")
    for node in ast.walk(ast.parse(src, path)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc and "README" in doc:
                hits.append(f"{path}:{node.body[0].lineno}")
    return hits


def test_no_comment_or_docstring_cites_the_readme():
    hits = [hit for path, src in _sources() for hit in _readme_citations(path, src)]
    assert not hits, f"comments or docstrings citing the README: {_listed(hits)}"
