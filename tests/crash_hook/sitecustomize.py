"""A simulated kill of benchmark.train, for the resume tests: Python imports this module at start-up
when tests/crash_hook is on PYTHONPATH (tests/crash.py's `killed` sets it and one variable).

    BENCH_CRASH_AFTER_UPDATE=N   os._exit(75) right after update N's checkpoint is written
    BENCH_CRASH_IN_UPDATE=N      os._exit(75) right after update N's learning rollouts are logged,
                                 before its checkpoint

Both patch benchmark.runlog.RunLog, which every learner kind's updates go through; the product
carries no hook.
"""

import os

AFTER = os.environ.get("BENCH_CRASH_AFTER_UPDATE")
IN = os.environ.get("BENCH_CRASH_IN_UPDATE")

if AFTER or IN:
    from benchmark.runlog import RunLog

    if AFTER:
        _save = RunLog.save_checkpoint

        def save_checkpoint(self, update, state_dict):
            path = _save(self, update, state_dict)
            if str(update) == AFTER:
                os._exit(75)
            return path

        RunLog.save_checkpoint = save_checkpoint

    if IN:
        _rollouts = RunLog.rollouts

        def rollouts(self, records):
            _rollouts(self, records)
            if records and str(records[0].get("update")) == IN:
                os._exit(75)

        RunLog.rollouts = rollouts
