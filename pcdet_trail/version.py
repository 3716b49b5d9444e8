from pcdet_trail import __version__

VERSION_TAG = "pcdet_trail+" + __version__
