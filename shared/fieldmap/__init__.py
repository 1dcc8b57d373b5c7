"""The field side of the building API: the gateway's point-mapping model (devices, addresses,
scaling, register codecs), its draft form (what discovery writes) and the shipped example
mappings. The gateway reads sites with it, the twin's virtual building serves one."""
