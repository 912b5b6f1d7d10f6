"""The controllers: the nominal law (eq. 14), the paper's method (nominal behind the shield),
scripted policies, and ``visform reproduce``."""

#: visform's own package, not PyPI's of the same name (checked by ``import visform``)
__visform__ = True
