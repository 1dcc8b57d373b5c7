"""The virtual building (issue #12 item 7): the twin FMU behind a Modbus TCP, OPC UA or
BACnet/IP server.

See README.md in this directory: ``ems vbuilding``, the PLC it plays, the faults it injects.
"""
