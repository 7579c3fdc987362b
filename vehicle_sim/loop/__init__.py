"""The closed loop without a bus: the controller's command record
(``controller``), a minimal reference controller, the fixed-step runner that
drives a cycle or course tick by tick, and the thesis's run metrics.

The plant's CAN node (``vehicle_sim.node``) runs this same loop with the
controller on the bus, and the bench runs it in-process; both sit above it."""
