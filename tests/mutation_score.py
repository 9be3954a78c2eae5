"""Mutation score of the last ``make mutate`` run, per module, from mutmut's records under ``mutants/``.

Not a test module (pytest collects ``test_*.py`` only).  Run as
``python -m tests.mutation_score [--min PERCENT] [PREFIX ...]``: one line per
mutated file (killed / tested, score), the total, and every surviving or
untested mutant by name (``mutmut show NAME`` prints its diff).  The score is
mutmut's own (``mutmut export-cicd-stats``): killed and timed-out mutants over
all checked ones; a mutant no selected test reaches counts as not killed.
``--equivalent FILE`` (``make mutate`` passes docs/mutation.md) reads the
survivors that file names in backquotes as equivalent or harmless, and adds the
score with those left out; a listed mutant that is now killed, or a survivor
the file does not list, is printed so the list can be kept true.  With
``--min``, exits 1 when the score (without the listed ones, if given) is below it.
``PREFIX`` keeps only mutants whose dotted name starts with one of them (e.g.
``service.core.angles``).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections import Counter
from pathlib import Path

#: mutmut's exit-code meanings (mutmut.stats.status_by_exit_code, repeated so this runs without mutmut installed)
#: killed, pytest internal error, timeouts, caught by the type check, and the test process crashed (SIGABRT -6,
#: SIGSEGV -11: a mutant that feeds a compiled kernel a wrong array; mutmut calls these suspicious / segfault)
KILLED = {1, 3, 36, 24, -24, 152, 255, 37, -6, -11}
SURVIVED = {0}
NO_TESTS = {5, 33}
NOT_COUNTED = {None, 34, 2}  # not checked yet, skipped, interrupted


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("prefixes", nargs="*", help="dotted module prefixes to keep (default: every mutated file)")
    parser.add_argument("--min", type=float, default=None, help="exit 1 when the total score is below this percent")
    parser.add_argument("--mutants", type=Path, default=Path("mutants"), help="mutmut's work folder")
    parser.add_argument("--equivalent", type=Path, default=None, help="a file naming the accepted survivors")
    args = parser.parse_args(argv)
    accepted: set[str] = set()
    if args.equivalent is not None:
        accepted = set(re.findall(r"`(service\.[^`\s]+__mutmut_\d+)`", args.equivalent.read_text(encoding="utf-8")))
    metas = sorted(args.mutants.rglob("*.py.meta"))
    if not metas:
        print(f"no mutmut results under {args.mutants}/: run `make mutate` first")
        return 1
    total: Counter[str] = Counter()
    lost: list[tuple[str, str]] = []
    for meta in metas:
        codes: dict[str, int | None] = json.loads(meta.read_text(encoding="utf-8"))["exit_code_by_key"]
        if args.prefixes:
            codes = {k: v for k, v in codes.items() if any(k.startswith(p) for p in args.prefixes)}
        if not codes:
            continue
        n: Counter[str] = Counter()
        for key, code in sorted(codes.items()):
            if code in NOT_COUNTED:
                n["unchecked"] += 1
            elif code in KILLED:
                n["killed"] += 1
            else:
                n["lost"] += 1
                lost.append(
                    (key, "survived" if code in SURVIVED else "no tests" if code in NO_TESTS else f"exit {code}")
                )
        total.update(n)
        tested = n["killed"] + n["lost"]
        score = 100.0 * n["killed"] / tested if tested else float("nan")
        extra = f", {n['unchecked']} not checked" if n["unchecked"] else ""
        name = meta.relative_to(args.mutants).as_posix().removesuffix(".meta")
        if tested:
            print(f"{name:45s} {n['killed']:4d} / {tested:4d} killed  {score:6.2f} %{extra}")
        else:
            print(f"{name:45s} not run ({n['unchecked']} mutants)")
    tested = total["killed"] + total["lost"]
    score = 100.0 * total["killed"] / tested if tested else 0.0
    print(f"{'total':45s} {total['killed']:4d} / {tested:4d} killed  {score:6.2f} %")
    for key, why in lost:
        note = "  (listed as equivalent)" if key in accepted else "  (NOT listed)" if args.equivalent else ""
        print(f"  {why:9s} {key}{note}")
    if args.equivalent is not None:
        listed = {key for key, _ in lost if key in accepted}
        real = tested - len(listed)
        score = 100.0 * total["killed"] / real if real else 0.0
        print(
            f"{'without the listed equivalent survivors':45s} {total['killed']:4d} / {real:4d} killed  {score:6.2f} %"
        )
        seen_keys = {key for key, _ in lost}
        stale = sorted(
            k for k in accepted if k not in seen_keys and any(k.startswith(p) for p in args.prefixes or [""])
        )
        for key in stale:
            print(
                f"  listed in {args.equivalent} but not a survivor of this run (killed, renumbered or not run): {key}"
            )
    return 1 if args.min is not None and score < args.min else 0


if __name__ == "__main__":
    sys.exit(main())
