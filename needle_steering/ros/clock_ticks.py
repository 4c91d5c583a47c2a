"""Periodic callbacks on the node clock: a timer on wall time, every /clock step on sim time."""

from rclpy.clock import JumpThreshold
from rclpy.duration import Duration


def create_ticks(node, period_s: float, callback):
    """
    Call `callback()` every `period_s` of wall time, or at every step of simulated time.

    Under use_sim_time a ROS-time timer only wakes when /clock moves the clock, and rclpy's
    events executor now and then misses such a wake (measured: 1 run in 3 of
    biopsy-3d-7-moving held the lockstep clock 5 s waiting for the device's truth). A clock
    jump callback runs inside the /clock callback instead, every step. The callbacks given
    here catch up to the clock's time, so being called at every step rather than once per
    period changes nothing but when they notice.

    :returns: the timer or the jump handle; keep it referenced, or the callback is dropped
    """
    if not node.get_parameter('use_sim_time').value:
        return node.create_timer(period_s, callback)
    threshold = JumpThreshold(min_forward=Duration(nanoseconds=1), min_backward=None,
                              on_clock_change=False)
    return node.get_clock().create_jump_callback(threshold,
                                                 post_callback=lambda _jump: callback())
