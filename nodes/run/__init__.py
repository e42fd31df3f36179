"""Running the stack: scenarios, child processes (``supervise``), CPU placement (``placement``), following a run
(``monitor``) and its result (``results``). ``launch.py`` puts them together."""
