"""The plant core: the e-4WD prototype's physics (thesis ch. 2).

Longitudinal dynamics (``longitudinal``), the two PMSMs with inverter losses
(``pmsm``), the battery (``battery``), the motor and coolant thermal model
(``thermal``), the ESP-hev brake blending (``esp_hev``), the front dog clutch
and its speed synchronisation (``clutch``), and ``model.Plant``, which steps
them together at the 10 ms tick. Parameters come from a TOML file
(``parameters``). Nothing here knows of a bus, a controller or the bench.
"""
