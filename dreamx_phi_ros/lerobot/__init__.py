"""ROS 2 bags -> LeRobot datasets (format v2.1 and v3.0), their validation and a clip reader.

Modules, one job each: ``topics`` (the YAML topic map), ``bag`` (reading rosbag2 files),
``decode`` (message -> numpy), ``sync`` (resampling onto the fps grid), ``video`` (PyAV encoding
and decoding), ``stats`` (LeRobot's statistics), ``episode`` (one bag -> staged episodes),
``writer_v21`` / ``writer_v30`` (assembling the dataset), ``validate``, ``reader`` (training clips)
and ``convert`` (the command).
"""

from __future__ import annotations
