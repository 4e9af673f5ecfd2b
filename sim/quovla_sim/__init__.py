"""The closed loop in MetaWorld: record expert demonstrations as ROS 2 MCAP logs, evaluate a
policy served by `quovla serve` through the real openpi-client. See sim/README.md."""
