"""The safety_filter as a managed (lifecycle) node: ``safety_filter --ros-args -p lifecycle:=true``.

The same node as SafetyFilterNode (the SafetyFilterBody mixin), started by a lifecycle manager
(nav2_lifecycle_manager, ``ros2 lifecycle set /safety_filter configure``) instead of at construction:

* configure: read and validate the parameters, build the filter and JIT-compile it; create the
  publishers (cmd, ~/shadow_cmd, ~/selected_policy, markers: lifecycle publishers), the subscriptions,
  ~/enable and the status timer. An invalid parameter fails the transition (FAILURE, the message naming
  the key logged and kept in ``last_error``); the node stays unconfigured and the process runs on.
* activate: nominal commands are answered (cmd published). Inputs are taken while inactive too, so the
  first command after activation is filtered against fresh state and obstacles.
* deactivate: no cmd (nor shadow / policy / markers); /diagnostics says ``inactive`` at WARN.
* cleanup (and shutdown, error): everything above is destroyed and the filter released: unconfigured,
  parameters can be changed freely again, and the next configure recompiles.

The node is always spun by rclpy's SingleThreadedExecutor (``executor: lean`` is not used): the lean
loop (lean_spin.py) takes its subscription priorities once, before configure creates them.
"""
from __future__ import annotations

from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.lifecycle.publisher import LifecyclePublisher

from .common import StartupError
from .safety_filter_body import SafetyFilterBody

SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


class LifecycleSafetyFilterNode(SafetyFilterBody, LifecycleNode):
    managed = True

    def __init__(self, **kwargs):
        super().__init__("safety_filter", **kwargs)      # parameters: declared by _declare (the schema)
        self._declare()
        self.active = False
        self.last_error = ""

    def _destroy_publisher(self, pub):
        if isinstance(pub, LifecyclePublisher):
            self.destroy_lifecycle_publisher(pub)
        else:
            self.destroy_publisher(pub)

    def _release(self):
        self.active = False
        if self.filter is not None or self._owned:
            self._close()

    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self._load()
            self._open(self.create_lifecycle_publisher)
        except Exception as exc:      # StartupError names the key; anything else (a bad topic name) too
            self.last_error = str(exc) if isinstance(exc, StartupError) else repr(exc)
            self.get_logger().error(f"configure failed: {self.last_error}")
            self._release()
            return FAILURE
        self.last_error = ""
        return super().on_configure(state)

    def on_activate(self, state) -> TransitionCallbackReturn:
        ret = super().on_activate(state)      # enables the lifecycle publishers
        self.active = ret == SUCCESS
        self.get_logger().info("activated: answering nominal commands")
        return ret

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.active = False
        self.get_logger().info("deactivated: no cmd published until activated again")
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self._release()
        return super().on_cleanup(state)

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self._release()
        return SUCCESS
