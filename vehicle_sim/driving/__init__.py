"""What the car is driven on and who drives it: driving cycles (``cycles``),
test-track courses along distance (``courses``), the cycle driver
(``driver``) and the course driver (``course_driver``)."""
