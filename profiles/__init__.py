"""Robot resource profiles, measurements, statistics, the release gate and reports."""
