"""Mutation testing: do a core module's own tests catch slips in its arithmetic,
comparisons and constants?

    .venv/bin/python tools/mutate.py facetissue_addon/face/registration.py
        [--tests tests/test_registration.py] [--sample 30] [--seed 1] [--timeout 300]
        [--list] [--no-baseline]

Each mutant is one slip put into a copy of the source tree: an arithmetic operator
swapped (+ -, * /, ** *), a comparison turned (< <=, > >=, == !=, and its opposite), a
sign dropped, a number changed (0 and 1 swapped, others doubled), ``and`` / ``or``
swapped, True / False swapped. The module's own test file runs on it (``-x``, with a
timeout); a mutant is caught when the tests fail or time out. Prints each survivor
(line and change) and the share caught. Standard library only.
"""

import argparse
import ast
import copy
import os
import pathlib
import random
import shutil
import subprocess
import sys
import tempfile

ROOT = pathlib.Path(__file__).resolve().parent.parent
SWAP_BIN = {ast.Add: ast.Sub, ast.Sub: ast.Add, ast.Mult: ast.Div, ast.Div: ast.Mult,
            ast.FloorDiv: ast.Mult, ast.Pow: ast.Mult, ast.Mod: ast.Mult,
            ast.MatMult: None, ast.BitAnd: ast.BitOr, ast.BitOr: ast.BitAnd}
SWAP_CMP = {ast.Lt: ast.LtE, ast.LtE: ast.Lt, ast.Gt: ast.GtE, ast.GtE: ast.Gt,
            ast.Eq: ast.NotEq, ast.NotEq: ast.Eq, ast.Is: ast.IsNot, ast.IsNot: ast.Is,
            ast.In: ast.NotIn, ast.NotIn: ast.In}
FLIP_CMP = {ast.Lt: ast.GtE, ast.LtE: ast.Gt, ast.Gt: ast.LtE, ast.GtE: ast.Lt}


def _docstring_nodes(tree) -> set[int]:
    ids = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
                ids.add(id(body[0].value))
    return ids


def sites(tree) -> list[tuple]:
    """(node index in ast.walk order, kind, detail) of every place a slip can go."""
    skip = _docstring_nodes(tree)
    out = []
    for k, node in enumerate(ast.walk(tree)):
        if isinstance(node, ast.BinOp) and SWAP_BIN.get(type(node.op)) is not None:
            out.append((k, "binop", SWAP_BIN[type(node.op)].__name__))
        elif isinstance(node, ast.AugAssign) and SWAP_BIN.get(type(node.op)) is not None:
            out.append((k, "augop", SWAP_BIN[type(node.op)].__name__))
        elif isinstance(node, ast.Compare):
            for j, op in enumerate(node.ops):
                if type(op) in SWAP_CMP:
                    out.append((k, "cmp", (j, SWAP_CMP[type(op)].__name__)))
                if type(op) in FLIP_CMP:
                    out.append((k, "cmp", (j, FLIP_CMP[type(op)].__name__)))
        elif isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            out.append((k, "neg", None))
        elif isinstance(node, ast.BoolOp):
            out.append((k, "bool", None))
        elif isinstance(node, ast.Constant) and id(node) not in skip:
            v = node.value
            if isinstance(v, bool):
                out.append((k, "const", not v))
            elif isinstance(v, (int, float)) and not isinstance(v, bool):
                new = 1 if v == 0 else 0 if v == 1 else v * 2
                out.append((k, "const", new))
    return out


def mutate(tree, site) -> tuple[ast.AST, int, str]:
    tree = copy.deepcopy(tree)
    k, kind, detail = site
    node = list(ast.walk(tree))[k]
    line = getattr(node, "lineno", 0)
    if kind in ("binop", "augop"):
        old = type(node.op).__name__
        node.op = getattr(ast, detail)()
        text = f"{old} -> {detail}"
    elif kind == "cmp":
        j, name = detail
        old = type(node.ops[j]).__name__
        node.ops[j] = getattr(ast, name)()
        text = f"{old} -> {name}"
    elif kind == "neg":
        parent = next(p for p in ast.walk(tree) for c in ast.iter_child_nodes(p) if c is node)
        for field, value in ast.iter_fields(parent):
            if value is node:
                setattr(parent, field, node.operand)
            elif isinstance(value, list):
                for i, item in enumerate(value):
                    if item is node:
                        value[i] = node.operand
        text = "-x -> x"
    elif kind == "bool":
        old = type(node.op).__name__
        node.op = ast.Or() if isinstance(node.op, ast.And) else ast.And()
        text = f"{old} -> {type(node.op).__name__}"
    else:
        text = f"{node.value!r} -> {detail!r}"
        node.value = detail
    return ast.fix_missing_locations(tree), line, text


def run_mutant(source_rel: str, code: str, tests: list[str], timeout: float) -> str:
    with tempfile.TemporaryDirectory(prefix="facetissue-mutant-") as tmp:
        dst = pathlib.Path(tmp) / "tree"
        # demo/ and docs/ stay: tests/tissue_cases.py imports demo/mediapipe_case.py, and
        # tests read docs/ (test_simulation the .json's schema)
        shutil.copytree(ROOT, dst, symlinks=True, ignore=shutil.ignore_patterns(
            ".git", "dist", "wheels", "__pycache__", ".pytest_cache"))
        (dst / source_rel).write_text(code)
        if (ROOT.parent / "shared").exists():  # the real-data tests find ../shared/data
            (pathlib.Path(tmp) / "shared").symlink_to(ROOT.parent / "shared")
        env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
        try:
            r = subprocess.run([str(ROOT / ".venv" / "bin" / "python"), "-m", "pytest", "-x",
                                "-q", "-p", "no:cacheprovider", *tests], cwd=dst, env=env,
                               capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return "timeout"
        if r.returncode == 5:
            return "no tests"
        return "survived" if r.returncode == 0 else "caught"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("module", help="core module path, e.g. facetissue_addon/face/registration.py")
    p.add_argument("--tests", nargs="*", help="test files (default tests/test_<module>.py)")
    p.add_argument("--sample", type=int, default=30, help="mutants to try (0: all)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--timeout", type=float, default=300.0)
    p.add_argument("--list", action="store_true", help="list the sites and stop")
    p.add_argument("--no-baseline", action="store_true",
                   help="skip the check that the unmutated tree's tests pass")
    args = p.parse_args()
    rel = pathlib.Path(args.module)
    source = (ROOT / rel).read_text()
    tree = ast.parse(source)
    tests = args.tests or [f"tests/test_{rel.stem}.py"]
    every = sites(tree)
    chosen = every if args.sample <= 0 or args.sample >= len(every) else \
        random.Random(args.seed).sample(every, args.sample)
    if args.list:
        for s in chosen:
            _t, line, text = mutate(tree, s)
            print(f"{rel}:{line}: {text}")
        return 0
    # the tests must pass on the unmutated tree, or every mutant counts as caught (a test
    # file that fails to import in the copy did so, and scored 100%)
    if not args.no_baseline:
        outcome = run_mutant(str(rel), source, tests, args.timeout)
        if outcome != "survived":
            print(f"{rel}: the unmutated tree's tests do not pass ({outcome}): no score",
                  flush=True)
            return 1
    caught = 0
    for n, s in enumerate(chosen, 1):
        mutant, line, text = mutate(tree, s)
        outcome = run_mutant(str(rel), ast.unparse(mutant), tests, args.timeout)
        caught += outcome != "survived"
        print(f"[{n}/{len(chosen)}] {rel}:{line}: {text}: {outcome}", flush=True)
    print(f"{rel}: {caught} of {len(chosen)} caught ({caught / max(len(chosen), 1):.0%}) "
          f"by {' '.join(tests)}; {len(every)} sites in all", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
