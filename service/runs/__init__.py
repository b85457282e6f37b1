"""A run, as one capability: what it is asked, how it is made, how a worker runs it, how it is shown.

- `requests`: the typed requests (a union keyed by kind), the flat body of POST /runs, and the
  options a run row keeps, parsed there only;
- `create`: a request checked against the database and the machines file, stored, handed to the queue;
- `lifecycle`: claim, heartbeat, machine lock and fencing token, checkpoint, finish (given a handler);
- `preemption`: a training lending the machine to a correction that pre-empts it;
- `handlers`: which handler runs a run, and `execute_run`, what RQ calls by name
  (`service.runs.handlers.execute_run`); `training`, `verification` and `correction` do the work;
- `dispatch`: RQ, and the reconciler of runs the queue lost; `embedded`: the same jobs in threads;
- `read`: a run in words (progress, what it waits for, its outcome); `series`: its readings and
  episodes; `view`: the run as the API shows it.

Nothing is re-exported here: import from the module that owns a name (the CLI's client commands import
`requests` alone, without SQLAlchemy or torch).
"""
