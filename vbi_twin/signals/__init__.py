"""Signal processing shared by the bag analysis and the live nodes: filters, resampling, pair metrics
(``dsp``) and the quality gate of measurements (``quality``)."""
