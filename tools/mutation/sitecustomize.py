"""Loaded by every Python process of a mutation run (tools/mutation/ is on its PYTHONPATH).

In mutmut's stats run (MUTANT_UNDER_TEST=stats) a subprocess that a test starts (`hil simulate` in
test_summary_recompute) records which mutated functions it called in its own mutmut state; at exit
this writes them to $MUTATION_HITS_DIR, where mutmut_harness.py picks them up for the test.
"""

import os

if os.environ.get("MUTANT_UNDER_TEST") == "stats" and os.environ.get("MUTATION_HITS_DIR"):
    import atexit
    import json
    import sys

    def _dump() -> None:
        st = sys.modules.get("mutmut.state")
        if st is None:
            return
        hits = sorted(st.state()._stats)
        if hits:
            d = os.environ["MUTATION_HITS_DIR"]
            os.makedirs(d, exist_ok=True)
            path = os.path.join(d, f"{os.getpid()}.json")
            with open(path + ".tmp", "w") as f:
                json.dump(hits, f)
            os.replace(path + ".tmp", path)

    atexit.register(_dump)
