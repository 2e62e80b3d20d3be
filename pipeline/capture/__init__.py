"""``relume capture``: HDR exposure brackets from Luxonis OAK cameras (depthai v3) into a camera's inbox.

Modules: :mod:`.settings` (validated config block), :mod:`.planning` (which exposures),
:mod:`.sources` (the source interface and a file-backed source), :mod:`.oak` (the
camera), :mod:`.writer` (frames, then the sidecar), :mod:`.schedule` (cadence and
daylight window), :mod:`.runner` (the unattended loop).
"""
