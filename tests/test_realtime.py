"""Real-time scheduling of a node: asked for in one thread, inherited by the threads it starts
(as a Zenoh session's are), given back on request, refused in one line where not permitted."""

from __future__ import annotations

import os
import resource
import subprocess
import sys
import threading

import pytest

from space.realtime import current_scheduling, realtime_priority, use_realtime_priority

linux_only = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="Linux only")


def _in_a_thread(work):
    """Run ``work`` in a thread of its own (the policy is per thread: the test runner's own
    threads are left alone) and return what it returned."""
    out = []
    worker = threading.Thread(target=lambda: out.append(work()))
    worker.start()
    worker.join(10)
    return out[0]


@linux_only
def test_threads_started_after_the_request_inherit_it_and_it_can_be_given_back() -> None:
    def work():
        problem = use_realtime_priority(7)
        if problem is not None:
            return problem, None, None, None
        seen = []
        child = threading.Thread(target=lambda: seen.append(current_scheduling()))
        child.start()
        child.join(5)
        mine = current_scheduling()
        use_realtime_priority(0)
        return None, mine, seen[0], current_scheduling()

    problem, mine, child, after = _in_a_thread(work)
    if problem is not None:
        assert os.geteuid() != 0 and "CAP_SYS_NICE" in problem
        pytest.skip(problem)
    assert (mine, child, after) == ("SCHED_FIFO 7", "SCHED_FIFO 7", "normal")
    assert current_scheduling() == "normal"  # the test's own thread never changed


@pytest.mark.slow
@linux_only
def test_without_permission_it_says_why_in_one_line_and_changes_nothing() -> None:
    # Imported first: the unprivileged user need not be able to read the checkout.
    code = (
        "import os\n"
        "from space.realtime import current_scheduling, realtime_priority, use_realtime_priority\n"
        "os.setuid(65534)\n"
        "print(use_realtime_priority(5)); print(current_scheduling())\n"
    )
    if os.geteuid() != 0:
        if resource.getrlimit(resource.RLIMIT_RTPRIO)[0] >= 5:
            pytest.skip("this user may use SCHED_FIFO 5 (its RTPRIO limit)")
        code = code.replace("os.setuid(65534)\n", "")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    problem, scheduling = done.stdout.strip().splitlines()
    assert problem.startswith("cannot use SCHED_FIFO priority 5: ") and "CAP_SYS_NICE" in problem
    assert scheduling == "normal"


def test_priorities_outside_1_to_99_are_refused() -> None:
    for bad in (-1, 100):
        with pytest.raises(ValueError, match="0 to 99"):
            use_realtime_priority(bad)


@linux_only
def test_inside_the_block_it_is_real_time_and_after_it_what_it_was_before() -> None:
    def work():
        problem = use_realtime_priority(3)
        if problem is not None:
            return problem, None
        seen = []
        with realtime_priority(7) as inside:
            seen.append(inside)
            seen.append(current_scheduling())
            child = threading.Thread(target=lambda: seen.append(current_scheduling()))
            child.start()
            child.join(5)
        seen.append(current_scheduling())
        with realtime_priority(0) as nothing:
            seen.append((nothing, current_scheduling()))
        use_realtime_priority(0)
        return None, seen

    problem, seen = _in_a_thread(work)
    if problem is not None:
        pytest.skip(problem)
    assert seen == [None, "SCHED_FIFO 7", "SCHED_FIFO 7", "SCHED_FIFO 3", (None, "SCHED_FIFO 3")]
