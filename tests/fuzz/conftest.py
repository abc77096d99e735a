"""Prints the number of fuzz cases tried per reader at the end of the run (normal pytest output)."""

from __future__ import annotations

from fuzz_harness import CASES, EXAMPLES, OUTCOMES


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if not CASES:
        return
    tr = terminalreporter
    tr.section(f"fuzz cases per reader (FUZZ_EXAMPLES={EXAMPLES} per property)")
    for reader in sorted(CASES):
        outcomes = ", ".join(f"{k} {n}" for k, n in OUTCOMES[reader].most_common())
        tr.write_line(f"{reader:<24} {CASES[reader]:>6} cases  ({outcomes})")
    tr.write_line(f"{'total':<24} {sum(CASES.values()):>6} cases")
