#!/usr/bin/env python3
"""Polish the gait files of a study folder that fail ``hzd-pin check`` (hzd_pin.study.polish_failed_checks).

    python scripts/study_polish.py DIR [DIR ...]

Runs check on converged points recorded without it, then makes each failing file again from its
own optimized point (projected-Newton polish at the file's tolerance, the guarded orbit re-solve)
and keeps it only if it passes; prints one line per file: key, CoT before -> after, result.
Nothing is re-optimized.  For studies made before the re-solve guard (``_file_violation``).
"""

import sys

from hzd_pin.study import polish_failed_checks


def main(argv) -> int:
    still = 0
    for folder in argv:
        for change in polish_failed_checks(folder):
            after = change["cot_after"]
            print(f"{change['key']}: CoT {change['cot_before']:.6f} -> "
                  f"{'-' if after is None else f'{after:.6f}'}: {change['after'][:200]}")
            still += change["after"] != "passes"
    return 1 if still else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
