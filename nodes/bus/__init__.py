"""The bus: Zenoh and in-memory transports (``transport``) and what every node loop shares (``node``)."""
