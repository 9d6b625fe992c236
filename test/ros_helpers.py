"""Shared set-up of the in-process node tests: nodes on one executor, a deadline-bounded spin, teardown."""
import contextlib
import time


@contextlib.contextmanager
def spun_nodes(make_nodes, wait_s: float = 15.0):
    """rclpy.init, the nodes of ``make_nodes()`` on one SingleThreadedExecutor; yields (nodes, spin_until)
    where ``spin_until(cond, what)`` spins until cond() or fails after wait_s. Everything is destroyed and
    rclpy shut down at exit, also when make_nodes raises half-way."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    nodes, ex = [], None
    try:
        for n in make_nodes():
            nodes.append(n)
        ex = SingleThreadedExecutor()
        for n in nodes:
            ex.add_node(n)

        def spin_until(cond, what):
            deadline = time.monotonic() + wait_s
            while not cond():
                if time.monotonic() > deadline:
                    raise AssertionError(f"timed out after {wait_s} s waiting for {what}")
                ex.spin_once(timeout_sec=0.02)

        yield nodes, spin_until
    finally:
        if ex is not None:
            ex.shutdown(timeout_sec=1.0)
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown()


@contextlib.contextmanager
def filter_node_io(config, namespace: str, changes: dict, wait_s: float = 20.0):
    """A safety_filter node from ``config`` (a params file) with ``changes`` over it, in ``namespace``,
    and a helper node publishing its state, obstacles and nominal and collecting its cmd and its own
    /diagnostics, discovered both ways. Yields io: node, spin_until, publishers state / obstacles /
    nominal, and the lists cmds (np arrays) and diags (DiagnosticStatus of this node)."""
    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import Float64MultiArray

    from plcbf_ros.nodes.common import overrides_from_file
    from plcbf_ros.nodes.safety_filter import SafetyFilterNode

    fqn = f"/{namespace}/safety_filter"

    def make():
        params = [p for p in overrides_from_file(config, "safety_filter") if p.name not in changes]
        yield SafetyFilterNode(parameter_overrides=params + [Parameter(k, value=v) for k, v in changes.items()],
                               namespace=namespace)
        yield rclpy.create_node(f"{namespace}_test_helper", namespace=namespace)

    with spun_nodes(make, wait_s) as ((node, helper), spin_until):
        io = {"node": node, "spin_until": spin_until, "cmds": [], "diags": [],
              "state": helper.create_publisher(JointState, "state", 10),
              "obstacles": helper.create_publisher(PointCloud2, "obstacles", 10),
              "nominal": helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)}
        helper.create_subscription(Float64MultiArray, "cmd", lambda m: io["cmds"].append(np.array(m.data)), 50)
        helper.create_subscription(DiagnosticArray, "/diagnostics", lambda m: io["diags"].extend(
            s for s in m.status if s.hardware_id == fqn), 200)
        spin_until(lambda: all(io[k].get_subscription_count() for k in ("state", "obstacles", "nominal"))
                   and node.pub_cmd.get_subscription_count() and node.pub_diag.get_subscription_count(), "discovery")
        yield io
