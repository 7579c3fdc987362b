"""The thesis's studies: chapter 3 (``chapter3``: the calibration study;
``chapter3_3`` with the switch predictor's ``predictor_*``), chapter 4
(``thermal_opt``, ``optimize``, ``observer_validation``) and chapter 5
(``track_analysis``, ``track_report``)."""
