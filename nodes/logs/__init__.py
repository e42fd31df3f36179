"""Recordings: the MCAP file as written and read (``mcap_file``), and a run decoded into arrays (``recording``)."""
