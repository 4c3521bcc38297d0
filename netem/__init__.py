"""teleop-netem: the Zenoh router that delays teleop traffic (see ``netem.relay``)."""
