"""Compiled (numba) kernels of the hub driver: the hot path of :mod:`drivers.compiled`.

One module per piece of the Python implementation it replaces, under the same names:
:mod:`.cobs` (``drivers.cobs.decode``), :mod:`.crc` (``zlib.crc32``), :mod:`.parse`
(``drivers.protocol.parse``), :mod:`.decoder` (``StreamDecoder``'s framing and seq
placement), :mod:`.ranges` (``RangeConverter.convert`` and ``GroupClock``), and
:mod:`.stream`, the one entry point. :mod:`.layout` names the slots of the state and
output arrays they share with the Python side. The Python modules stay the reference:
the tests check these kernels against them.
"""
