"""Data: captures to rays. The dataparsers (and the bundled scene), the input checks, the datamanager and the scene description derived from the poses."""
