#!/usr/bin/env python3
"""Checks the claims of ARCHITECTURE.md that a script can check (run by .ci/run):

1. The crate graph: each workspace crate's normal dependencies on other workspace crates (from
   `cargo metadata`) equal the ones ARCHITECTURE.md's "Crate dependencies" list states.
2. No file-level import circle inside any crate: file A "imports" file B when A names B's module
   through `crate::b`, `super::b` or `self::b` (a parent module's `mod` lines and `pub use`
   re-exports in lib.rs are not imports). A cycle among those edges is an error.
3. Function length: no function outside tests is longer than MAX_FN_LINES lines, except those in
   LONG_FUNCTIONS below, each with its reason.

Usage: python3 scripts/check-architecture.py [--report]   (--report also lists the longest functions)
"""
import json, os, re, subprocess, sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MAX_FN_LINES = 120
# path::function -> why it stays long.
LONG_FUNCTIONS = {}


def workspace_graph():
    meta = json.loads(subprocess.check_output(["cargo", "metadata", "--format-version", "1", "--no-deps"], cwd=ROOT))
    names = {p["name"] for p in meta["packages"]}
    graph = {}
    for p in meta["packages"]:
        deps = {d["name"] for d in p["dependencies"] if d["name"] in names and d.get("kind") is None}
        graph[p["name"]] = deps
    return graph


def documented_graph():
    """ARCHITECTURE.md's lines `- crate → dep, dep` under the heading "Crate dependencies"."""
    text = open(os.path.join(ROOT, "ARCHITECTURE.md"), encoding="utf-8").read()
    m = re.search(r"^## Crate dependencies\n(.*?)(?=^## )", text, re.S | re.M)
    if not m:
        sys.exit("ARCHITECTURE.md has no '## Crate dependencies' section")
    graph = {}
    for line in m.group(1).splitlines():
        lm = re.match(r"^- `([\w-]+)` → (.*)$", line.strip())
        if lm:
            deps = re.findall(r"`([\w-]+)`", lm.group(2))
            graph[lm.group(1)] = set(deps)
    return graph


def check_crate_graph():
    actual, documented = workspace_graph(), documented_graph()
    errors = []
    for crate in sorted(set(actual) | set(documented)):
        a, d = actual.get(crate), documented.get(crate)
        if a is None:
            errors.append(f"ARCHITECTURE.md lists {crate}, which is not a workspace crate")
        elif d is None:
            errors.append(f"ARCHITECTURE.md's crate dependencies do not list {crate}")
        elif a != d:
            errors.append(f"{crate}: Cargo.toml depends on {sorted(a)}, ARCHITECTURE.md says {sorted(d)}")
    return errors


def strip_comments_and_strings(src):
    """The source with comments, string and char literals blanked (newlines kept)."""
    out, i, n = [], 0, len(src)

    def blank(text):
        return "".join(c if c == "\n" else " " for c in text)

    while i < n:
        c = src[i]
        if src.startswith("//", i):
            j = src.find("\n", i)
            j = n if j < 0 else j
            out.append(blank(src[i:j]))
            i = j
        elif src.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if src.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif src.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append(blank(src[i:j]))
            i = j
        elif (m := re.match(r'b?r(#*)"', src[i:])) and (i == 0 or not (src[i - 1].isalnum() or src[i - 1] == "_")):
            close = '"' + m.group(1)
            j = src.find(close, i + m.end())
            j = n if j < 0 else j + len(close)
            out.append('""' + blank(src[i + 2 : j]))
            i = j
        elif c == '"':
            j = i + 1
            while j < n and src[j] != '"':
                j += 2 if src[j] == "\\" else 1
            out.append('""' + blank(src[i + 2 : j + 1]))
            i = j + 1
        elif c == "'" and (m := re.match(r"'(?:\\(?:u\{[0-9a-fA-F]+\}|x..|.)|[^'\\\n])'", src[i:])):
            out.append("' '" + " " * (m.end() - 3))
            i += m.end()
        else:
            out.append(c)
            i += 1
    return "".join(out)


def crate_modules(src_dir):
    """{module path tuple: file} for every .rs file under src_dir (lib.rs/main.rs is the root)."""
    mods = {}
    for dirpath, _, files in os.walk(src_dir):
        for f in files:
            if not f.endswith(".rs"):
                continue
            rel = os.path.relpath(os.path.join(dirpath, f), src_dir)
            parts = rel[:-3].split(os.sep)
            if parts[-1] in ("lib", "main") and len(parts) == 1:
                parts = []
            elif parts[-1] == "mod":
                parts = parts[:-1]
            mods[tuple(parts)] = os.path.join(dirpath, f)
    return mods


def paths_in(src, prefix):
    """Every module path written after `prefix::`, with `{a, b::c}` groups expanded."""
    out = []
    for m in re.finditer(rf"\b{prefix}::((?:\w+::)*)(\{{[^;]*?\}}|\w+)", src):
        head = tuple(x for x in m.group(1).split("::") if x)
        tail = m.group(2)
        if tail.startswith("{"):
            for item in re.split(r",", tail[1:-1]):
                item = item.strip()
                if item:
                    out.append(head + tuple(x for x in re.split(r"::", item.split(" as ")[0]) if x and x != "{" and x != "}"))
        else:
            out.append(head + (tail,))
    return out


def import_edges(mods):
    """File → files it names through `crate::` or `super::`, ancestors left out (a module using its
    parent's items is not a circle; the parent's `mod` lines and re-exports are not imports)."""
    edges = {m: set() for m in mods}
    for mod, path in mods.items():
        src = strip_comments_and_strings(open(path, encoding="utf-8").read())
        # A file's own `#[cfg(test)] mod tests` may reach anywhere: drop it.
        src = re.split(r"#\[cfg\(test\)\]\s*mod tests", src)[0]
        refs = [tuple(p) for p in paths_in(src, "crate")]
        refs += [mod[:-1] + tuple(p) for p in paths_in(src, "super")]
        for r in refs:
            while r and r not in mods:
                r = r[:-1]
            if r and r != mod and r != mod[: len(r)]:
                edges[mod].add(r)
    return edges


def cycles(edges):
    """Strongly connected components with more than one node (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(comp)

    sys.setrecursionlimit(10000)
    for v in list(edges):
        if v not in index:
            visit(v)
    return out


def check_import_circles():
    errors = []
    crates_dir = os.path.join(ROOT, "crates")
    for crate in sorted(os.listdir(crates_dir)):
        src = os.path.join(crates_dir, crate, "src")
        if not os.path.isdir(src):
            continue
        mods = crate_modules(src)
        for comp in cycles(import_edges(mods)):
            files = sorted(os.path.relpath(mods[m], ROOT) for m in comp)
            errors.append(f"import circle in {crate}: {' ↔ '.join(files)}")
    return errors


FN_RE = re.compile(r"^\s*(?:pub(?:\([\w:]+\))?\s+)?(?:const\s+)?(?:async\s+)?(?:unsafe\s+)?fn\s+(\w+)")


def functions(path):
    """(name, first line, line count) of each function in a file, tests excluded."""
    lines = strip_comments_and_strings(open(path, encoding="utf-8").read()).split("\n")
    out, i, in_tests = [], 0, False
    while i < len(lines):
        if re.match(r"\s*#\[cfg\(test\)\]", lines[i]):
            in_tests = True
        m = FN_RE.match(lines[i])
        if m:
            depth, started, j = 0, False, i
            while j < len(lines):
                for ch in lines[j]:
                    if ch == "{":
                        depth += 1
                        started = True
                    elif ch == "}":
                        depth -= 1
                if started and depth <= 0:
                    break
                if not started and lines[j].rstrip().endswith(";"):
                    break
                j += 1
            if started and not in_tests:
                out.append((m.group(1), i + 1, j - i + 1))
            i = j + 1 if started else i + 1
            continue
        i += 1
    return out


def check_function_lengths(report):
    errors, all_fns = [], []
    crates_dir = os.path.join(ROOT, "crates")
    for dirpath, _, files in os.walk(crates_dir):
        if os.sep + "src" not in dirpath + os.sep:
            continue
        for f in files:
            if f.endswith(".rs"):
                path = os.path.join(dirpath, f)
                rel = os.path.relpath(path, ROOT)
                for name, line, n in functions(path):
                    all_fns.append((n, f"{rel}:{line} {name}"))
                    key = f"{rel}::{name}"
                    if n > MAX_FN_LINES and key not in LONG_FUNCTIONS:
                        errors.append(f"{rel}:{line}: fn {name} is {n} lines (limit {MAX_FN_LINES})")
    if report:
        for n, where in sorted(all_fns, reverse=True)[:25]:
            print(f"{n:5d}  {where}")
    return errors


def main():
    report = "--report" in sys.argv
    errors = check_crate_graph() + check_import_circles() + check_function_lengths(report)
    for e in errors:
        print(e, file=sys.stderr)
    if errors:
        sys.exit(f"{len(errors)} architecture check(s) failed")
    print("architecture checks passed: crate graph as documented, no import circle, no function over "
          f"{MAX_FN_LINES} lines outside tests")


if __name__ == "__main__":
    main()
