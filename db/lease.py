"""A claimed job's lease kept alive from a thread while its worker runs it (the trainer's
training jobs, the sim pool's seeding jobs; design.md section 10).

`JobHeartbeat` extends the lease every `lease_s / 4` (`db.queue.heartbeat`). When a beat
finds the job no longer held by its worker, it tells a job another worker took over (its
lease expired meanwhile: `lost` is set, and the worker should stop and write nothing) from
one the worker itself just ended, a beat late (`db.queue.job_finished`: no warning then).
A failed beat is logged and the next one tries again; a beat waits at most
`HEARTBEAT_LOCK_WAIT_S` for a lock (the sim pool's batch heartbeat too).
"""

from __future__ import annotations

import logging
import threading

from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session, sessionmaker

from db import queue
from db.engine import brief_lock_wait, describe_error
from db.models import Job

log = logging.getLogger(__name__)

HEARTBEAT_LOCK_WAIT_S = 2.0
"""How long a heartbeat's write waits for a lock; a beat that does not get it is tried again
at the next one. A beat waiting SQLite's 30 s busy timeout (another process holding the file)
held the end of the work it rides on with it, since stopping waits for the beat in flight: a
stopping sim worker overran its grace and its supervisor killed it."""

STOP_GRACE_S = 5.0
"""How much longer than a beat's lock wait `stop` waits for a beat in flight to end."""


class JobHeartbeat(threading.Thread):
    """Extends `job_id`'s lease for `worker_id` every `lease_s / 4`; sets `lost` when
    another worker has it. `what` names the job and `holder` its kind of worker in the log
    ("seed job", "worker"); `read_sessions` (default `sessions`) asks whether it ended."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        worker_id: str,
        job_id: str,
        lease_s: float,
        *,
        read_sessions: sessionmaker[Session] | None = None,
        what: str = "job",
        holder: str = "worker",
        lock_wait_s: float = HEARTBEAT_LOCK_WAIT_S,
    ) -> None:
        super().__init__(name=f"heartbeat-{job_id}", daemon=True)
        self.sessions = sessions
        self.read_sessions = read_sessions or sessions
        self.worker_id = worker_id
        self.job_id = job_id
        self.lease_s = lease_s
        self.what = what
        self.holder = holder
        self.lock_wait_s = lock_wait_s
        engine = sessions.kw["bind"]
        assert isinstance(engine, Engine), "a heartbeat's sessions are bound to an engine"
        self.engine = engine
        self.done = threading.Event()
        self.lost = threading.Event()

    def run(self) -> None:
        while not self.done.wait(self.lease_s / 4.0):
            try:
                with brief_lock_wait(self.engine, self.lock_wait_s) as session:
                    held = queue.heartbeat(
                        session, Job, [self.job_id], self.worker_id, lease_s=self.lease_s
                    )
            except Exception as exc:  # the next beat tries again
                log.warning(
                    "%s: %s heartbeat failed: %s", self.worker_id, self.what, describe_error(exc)
                )
                continue
            if self.job_id not in held:
                if not self._finished():  # not just ended by this worker, a beat late
                    log.warning(
                        "%s: %s %s was taken over by another %s",
                        self.worker_id,
                        self.what,
                        self.job_id,
                        self.holder,
                    )
                    self.lost.set()
                return

    def _finished(self) -> bool:
        try:
            with self.read_sessions() as session:
                return queue.job_finished(session, self.job_id)
        except Exception:
            return False

    def stop(self) -> None:
        self.done.set()
        self.join(timeout=self.lock_wait_s + STOP_GRACE_S)
