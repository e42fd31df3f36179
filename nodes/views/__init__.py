"""What a person looks at: Rerun logging shared by the live viewer and the file view (``rerun_log``)."""
