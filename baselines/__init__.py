"""The controllers: the nominal law (eq. 14), the paper's method (nominal behind the shield),
scripted policies, and ``visform reproduce``."""
