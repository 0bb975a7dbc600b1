"""Counts and survivors of the mutants matching the given mutmut name patterns, read from
.mutants/ (what `mutmut run` left there): `python scripts/mutation_report.py PATTERN...`."""

from __future__ import annotations

import fnmatch
import json
import sys
from collections import Counter
from pathlib import Path

from mutmut.stats import status_by_exit_code

# What a test run that stops early is not: an answer about the mutant.
UNANSWERED = ("survived", "no tests", "not checked", "suspicious")


def main(patterns: list[str]) -> int:
    counts: Counter[str] = Counter()
    listed: list[str] = []
    for meta in sorted(Path(".mutants").rglob("*.py.meta")):
        codes = json.loads(meta.read_text())["exit_code_by_key"]
        for name, code in codes.items():
            if any(fnmatch.fnmatch(name, p) for p in patterns):
                status = status_by_exit_code[code]
                counts[status] += 1
                if status in UNANSWERED[:2]:
                    listed.append(f"{status}: {name}")
    total = sum(counts.values())
    print(f"   {total} mutants: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items())))
    for line in listed:
        print(f"   {line}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
