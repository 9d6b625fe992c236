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
