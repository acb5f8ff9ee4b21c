"""ROS 2 interoperability (issue 18): rosbag2 bags, rmw_zenoh topics in and out.

One module per job: ``types`` (the rosbags type store and RIHS01 type hashes), ``messages``
(magicmap readings and maps to and from ROS messages), ``bags`` (rosbag2 reading and writing,
sqlite3 and MCAP), ``keys`` (the Zenoh key of a ROS topic under rmw_zenoh and under
zenoh-bridge-ros2dds), ``attachment`` (rmw_zenoh's per-sample attachment), ``liveliness``
(rmw_zenoh's graph tokens), ``output`` (map and fleet published as ROS topics), ``source``
(live sensor input from ROS topics). See ``docs/ros2.md``.
"""
