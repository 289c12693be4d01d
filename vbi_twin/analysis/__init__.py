"""What the twin infers from measurements: synthetic records (``synth``), the scenario a bag is compared
with (``twin``), comparison (``compare``), vehicle events and their identification (``detect``, ``events``,
``identify``), model calibration (``calibrate``) and virtual sensing (``estimate``), and their figures.

Reading and writing rosbag2 files is :mod:`vbi_twin.bags`; shared signal processing is
:mod:`vbi_twin.signals`.
"""
