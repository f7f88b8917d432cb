"""The client of DISK-Serve, its own light distribution (``disk-client``: no torch, no import of the
server): the wire contract (:mod:`.protocol`; the server imports it), the clients of the HTTP
gateway (:mod:`.gateway`) and of Triton (:mod:`.triton`), one :class:`~.step.Step` type for both,
flags derived from the wire models (:mod:`.flags`), the one formatter of validation errors
(:mod:`.errors`), and the files of a rollout (:mod:`.outputs`, :mod:`.viz`)."""

__version__ = "0.1.0"
