"""The local API: the JSON-RPC 2.0 server on the Unix socket (lifecycle, connections, admission, framing,
dispatch, methods, subscriptions), the socket file, the shared-memory pose channel, and the two clients
(``Client`` for the socket, ``PoseReader`` for the channel).

The server sees the daemon only through ``riftd.core.contracts.PipelineView``; it imports
``riftd.core`` and ``riftd.tracking`` (the pose reader predicts as the tracker does), never
``riftd.daemon``, a driver, the command line or the simulators.
"""
