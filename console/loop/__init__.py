"""The control loop in a process of its own (``softarm serve``), and what reaches it; and the
synchronous loop that runs a controller against a simulator off the console.

- :mod:`console.loop.core`: the synchronous closed loop (experiments, tuning trials, the bench);
- :mod:`console.loop.process`: the loop process (the runtime, the robot, the recorder) and
  the UI process's handle on it;
- :mod:`console.loop.client`: the runtime's API in the UI process (requests, and the state
  off the board);
- :mod:`console.loop.rpc`, :mod:`console.loop.board`: the two channels between them;
- :mod:`console.loop.api`: the one list of what the UI may ask;
- :mod:`console.loop.realtime`: the loop thread's scheduling.
"""
