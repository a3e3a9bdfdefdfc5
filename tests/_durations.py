"""Refresh ``tests/durations.json`` (the order the suite's files run in, see ``conftest``)
from the ``--durations=0`` report of both tiers:

    pytest --durations=0 > /tmp/default.txt; pytest -m slow --durations=0 > /tmp/slow.txt
    python tests/_durations.py /tmp/default.txt /tmp/slow.txt

Each test's setup, call and teardown seconds are summed; tests under a second are left out
(they weigh one second each)."""

import json
import re
import sys
from pathlib import Path

LINE = re.compile(r"^([0-9.]+)s (?:call|setup|teardown)\s+(\S+)")


def main(reports: list[str]) -> None:
    seconds: dict[str, float] = {}
    for report in reports:
        for line in Path(report).read_text().splitlines():
            match = LINE.match(line)
            if match:
                nodeid = match.group(2)
                seconds[nodeid] = seconds.get(nodeid, 0.0) + float(match.group(1))
    kept = {k: round(v, 1) for k, v in sorted(seconds.items()) if v >= 1.0}
    out = Path(__file__).with_name("durations.json")
    out.write_text(json.dumps(kept, indent=0) + "\n")
    print(f"{out}: {len(kept)} tests, {sum(kept.values()):.0f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
