"""Configuration: the rover config, scenario files and their conversion to the drivers' specs.

==========================  ===================================================================
:mod:`.rover`               the rover config schema (typed, validated, immutable) and its loading
:mod:`.scenario`            the scenario schema and its loading
:mod:`.fields`              the one mechanism for numbers (``Range``, ``Ordered``) and messages
:mod:`.yamlio`              strict YAML / JSON reading (size, aliases, duplicate keys)
:mod:`.addresses`           syntax of zenoh endpoints and CAN channels
:mod:`.urdf`                the URDF as start-up loads it (pinocchio), its joints and limits
:mod:`.drives`              config -> the drivers' actuator and bus specs
:mod:`.preflight`           every start-up check that needs no bus (check-config and start-up)
==========================  ===================================================================
"""
