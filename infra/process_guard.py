"""No orphans: a supervisor that takes its whole process tree down with it (Linux).

A command that starts helper processes (Prefect's temporary API server, a Dask
LocalCluster's workers, an ``mlflow server`` in its own session) normally stops them
in ``finally``/``atexit`` code, which does not run when the command is SIGKILLed, and
does not run in full on SIGTERM either (Prefect re-raises SIGTERM on itself once it has
marked the flow run crashed). The orphans then live on under PID 1.

:func:`supervise` closes that hole with two mechanisms that cover each other:

* the supervisor is a *child subreaper* (``prctl(PR_SET_CHILD_SUBREAPER)``): every
  process orphaned below it is re-parented to it, not to PID 1, so when the command (its
  child) exits, however it exits, the supervisor still finds all that is left of the
  tree, SIGKILLs it, reaps it, and only then exits with the command's status;
* the command holds the read end of a pipe whose only write end the supervisor holds
  (:func:`exit_with_supervisor`): EOF means the supervisor is gone (SIGKILL of its PID
  included), and the command SIGKILLs its own descendants and then exits.

Descendants are found through ``/proc/<pid>/stat`` parent links (a scan of /proc:
``/proc/<pid>/task/<tid>/children`` needs CONFIG_PROC_CHILDREN, which not every kernel
has), not process groups or sessions: a helper that calls ``setsid`` (as
``mlflow server`` here does) leaves the group but cannot leave the tree below a
subreaper. Signals go through pidfds, so a recycled pid is never hit. Only the standard library is
imported (os, signal, ctypes, ...), so the supervisor starts in milliseconds.
"""

from __future__ import annotations

import os
import signal
import stat
import sys
import time

PR_SET_CHILD_SUBREAPER = 36
SI_KERNEL = 0x80  # si_code of a signal the kernel sent (the terminal's ^C and ^\ among them)

# Signals the supervisor waits for instead of acting on them (blocked, then sigtimedwait).
_WATCHED = (signal.SIGCHLD, signal.SIGTERM, signal.SIGHUP, signal.SIGINT, signal.SIGQUIT)
# Passed on to the command whatever sent them.
_FORWARDED = (signal.SIGTERM, signal.SIGHUP)
# Passed on only when a process sent them (kill(2)): the terminal sends ^C / ^\ to the
# whole foreground process group, the command included, so it has them already.
_FORWARDED_UNLESS_TERMINAL = (signal.SIGINT, signal.SIGQUIT)
# A command that died of one of these makes the supervisor die of the same signal (what
# a shell, whose scripts stop on a child killed by SIGINT, expects); others (the
# core-dumping ones) give exit status 128 + signal, without a core of the supervisor.
_MIRRORED = {signal.SIGHUP, signal.SIGINT, signal.SIGKILL, signal.SIGTERM, signal.SIGPIPE,
             signal.SIGALRM, signal.SIGUSR1, signal.SIGUSR2}

TERM_GRACE_S = 15.0  # after a forwarded SIGTERM/SIGHUP, SIGKILL the command if still running
KILL_TIMEOUT_S = 10.0  # give up waiting for SIGKILLed descendants to die (D state) after this


def supported() -> bool:
    """Linux with /proc; the module is imported only there."""
    return sys.platform.startswith("linux") and os.path.isdir("/proc/self")


def set_child_subreaper(on: bool = True) -> bool:
    """Marks this process a child subreaper (or no longer); False where that fails."""
    if not supported():
        return False
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_CHILD_SUBREAPER, int(on), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


# -- the process tree, from /proc ---------------------------------------------------


def proc_stat(pid: int) -> tuple[int, str, int] | None:
    """(parent pid, state letter, start time in clock ticks) of ``pid``; None when gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            data = f.read()
        fields = data[data.rindex(b")") + 2:].split()  # after "pid (comm) ", comm may hold spaces
        return int(fields[1]), fields[0].decode(), int(fields[19])
    except (OSError, ValueError, IndexError):
        return None


def _children_map() -> dict[int, list[int]]:
    children: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            st = proc_stat(int(name))
            if st is not None:
                children.setdefault(st[0], []).append(int(name))
    return children


def descendants(root: int | None = None) -> dict[int, tuple[str, int]]:
    """Every process below ``root`` (default: this one): pid -> (state, start time)."""
    root = os.getpid() if root is None else root
    children = _children_map()
    out: dict[int, tuple[str, int]] = {}
    todo = list(children.get(root, ()))
    while todo:
        pid = todo.pop()
        st = proc_stat(pid)
        if st is None or pid in out:
            continue
        out[pid] = (st[1], st[2])
        todo.extend(children.get(pid, ()))
    return out


def _sigkill(pid: int, start: int) -> None:
    """SIGKILL ``pid`` if it is still the process that started at ``start`` (a pidfd
    pins the process, so a recycled pid is never hit)."""
    try:
        fd = os.pidfd_open(pid)
    except (AttributeError, OSError):  # no pidfd (kernel < 5.3) or already gone
        fd = None
    try:
        st = proc_stat(pid)
        if st is None or st[2] != start:
            return
        if fd is not None:
            signal.pidfd_send_signal(fd, signal.SIGKILL)
        else:
            os.kill(pid, signal.SIGKILL)
    except OSError:
        pass
    finally:
        if fd is not None:
            os.close(fd)


def _reap(skip: int | None = None) -> dict[int, int]:
    """Reaps every exited child of this process without blocking: pid -> wait status."""
    out = {}
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return out
        if pid == 0:
            return out
        out[pid] = status


def kill_descendants(timeout_s: float = KILL_TIMEOUT_S) -> int:
    """SIGKILLs every descendant of this process, again and again until none is left
    alive (one forked between two passes is caught by the next), reaping those that are
    (or, below a subreaper, become) its children. Returns how many it signalled."""
    deadline = time.monotonic() + timeout_s
    signalled: set[tuple[int, int]] = set()
    while True:
        alive = {pid: start for pid, (state, start) in descendants().items() if state not in "ZX"}
        for pid, start in alive.items():
            _sigkill(pid, start)
            signalled.add((pid, start))
        _reap()
        if not alive or time.monotonic() > deadline:
            break
        time.sleep(0.02)
    _reap()
    return len(signalled)


# -- the command's side --------------------------------------------------------------


def exit_with_supervisor(token: str) -> bool:
    """In the supervised command: starts a daemon thread that waits on the supervisor's
    pipe (``token`` says which fd and which pipe) and, at EOF, SIGKILLs every descendant
    and exits. False (nothing started) when the token does not name an open pipe of
    this process: a stale variable, not a supervisor."""
    try:
        fd_text, ino_text = token.split(":")
        fd, ino = int(fd_text), int(ino_text)
        st = os.fstat(fd)
    except (ValueError, OSError):
        return False
    if not stat.S_ISFIFO(st.st_mode) or st.st_ino != ino:
        return False
    os.set_inheritable(fd, False)  # the command's own children need not hold it

    def watch() -> None:
        try:
            while os.read(fd, 512):  # the supervisor never writes; EOF is its death
                pass
        except OSError:
            pass
        try:  # one line, then silence: the tracebacks of the helpers killed next are noise
            os.write(2, b"gear: the supervising process is gone; stopping everything this command started\n")
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
        except OSError:
            pass
        set_child_subreaper()  # grandchildren orphaned by the kills come here, to be killed too
        kill_descendants()
        os._exit(128 + signal.SIGKILL)

    import threading

    threading.Thread(target=watch, name="exit-with-supervisor", daemon=True).start()
    return True


# -- the supervisor's side -----------------------------------------------------------


def _exit_like(status: int) -> int:
    """The supervisor's own end for the command's wait status: the same exit code, or
    death by the same signal (128 + signal for core-dumping ones)."""
    if os.WIFEXITED(status):
        return os.WEXITSTATUS(status)
    sig = os.WTERMSIG(status)
    if sig in _MIRRORED:
        sys.stdout.flush()
        sys.stderr.flush()
        if sig != signal.SIGKILL:
            signal.signal(sig, signal.SIG_DFL)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {sig})
        os.kill(os.getpid(), sig)
        time.sleep(1)  # the signal is delivered before kill() returns; this is not reached
    return 128 + sig


def supervise(argv: list[str], env: dict[str, str], token_var: str) -> int | None:
    """Runs ``argv`` (``argv[0]`` a path) as a child with ``env`` plus ``token_var``
    (for :func:`exit_with_supervisor`), forwards SIGTERM/SIGHUP (and SIGINT/SIGQUIT a
    process, not the terminal, sent), and when the child ends kills and reaps whatever
    is left below this process; then returns the child's exit code, or dies of the
    signal it died of. None when this process cannot be a subreaper (run in-process)."""
    if not set_child_subreaper():
        return None
    old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, _WATCHED)
    read_end, write_end = os.pipe()  # both close-on-exec; the read end is made inheritable
    os.set_inheritable(read_end, True)
    child_env = dict(env)
    child_env[token_var] = f"{read_end}:{os.fstat(read_end).st_ino}"
    try:
        child = os.posix_spawn(argv[0], argv, child_env, setsigmask=old_mask,
                               setsigdef=(signal.SIGPIPE, signal.SIGXFSZ))  # as subprocess' restore_signals
    except BaseException:
        os.close(write_end)
        set_child_subreaper(False)
        signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
        raise
    finally:
        os.close(read_end)
    status = None
    kill_at = None
    while status is None:
        info = signal.sigtimedwait(_WATCHED, 0.5)
        if info is not None and info.si_signo != signal.SIGCHLD:
            sig = info.si_signo
            if sig in _FORWARDED or (sig in _FORWARDED_UNLESS_TERMINAL and info.si_code != SI_KERNEL):
                try:
                    os.kill(child, sig)
                except ProcessLookupError:
                    pass
                if sig in _FORWARDED and kill_at is None:
                    kill_at = time.monotonic() + TERM_GRACE_S
        if kill_at is not None and time.monotonic() > kill_at:
            try:
                os.kill(child, signal.SIGKILL)
            except ProcessLookupError:
                pass
            kill_at = float("inf")
        # reap the child and any orphan that came here and has exited since
        status = _reap().get(child)
    kill_descendants()
    os.close(write_end)
    while signal.sigtimedwait(_WATCHED, 0) is not None:  # a late ^C is not raised at the caller:
        pass  # the command has ended
    set_child_subreaper(False)
    signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
    return _exit_like(status)
