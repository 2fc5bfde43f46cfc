"""Every file name of the map format, in one place (folder layout: :mod:`wildnav.mapformat`).

A map folder and a flight bundle hold the same members; a bundle adds :data:`BUNDLE_MANIFEST` and
:data:`SUMS_NAME`.
"""

MAP_FORMAT = "wildnav-map"
MAP_FORMAT_VERSION = 1  # what `tilegen build` writes: a map of one imagery layer
LAYERED_FORMAT_VERSION = 2  # a map with refreshed imagery layers (layers/<name>/, `tilegen refresh`)
READABLE_FORMAT_VERSIONS = (MAP_FORMAT_VERSION, LAYERED_FORMAT_VERSION)  # what this wildnav reads

MANIFEST_NAME = "map.json"  # the manifest (MapManifest)
CSV_NAME = "map.csv"  # the original wildnav layout (CSV_COLUMNS)
ATTRIBUTION_NAME = "ATTRIBUTION.txt"
TILES_DIR = "tiles"  # tiles/<tile-id>.tif
FEATURES_DIR = "features"  # features/<conf>/<tile-id>.npz, and the tile index beside them
LAYERS_DIR = "layers"  # layers/<name>/: a refreshed imagery layer, itself a map folder of the touched tiles
PREVIEWS_DIR = "previews"  # previews/<tile-id>.jpg (a bundle packed with --tiles preview)
CACHE_SUFFIX = ".npz"

# the tile index of one extractor configuration (wildnav.retrieval), in features/<conf>/
INDEX_FILE = "index.faiss"  # the FAISS index (vector id = row in the tile-id table)
INDEX_META = "index.json"  # format, version, conf, settings, and per tile its vectors and cache checksum
INDEX_TRAINED = "index.trained.faiss"  # a bundle's index without codes: the trained, empty index
INDEX_LISTS = "index.lists.npy"  # ... and the inverted list of each vector (empty for a flat index)

# flight bundles (.wnav)
BUNDLE_FORMAT = "wildnav-bundle"
BUNDLE_VERSION = 1
BUNDLE_MANIFEST = "bundle.json"
SUMS_NAME = "SHA256SUMS"
BUNDLE_SUFFIX = ".wnav"

CSV_COLUMNS = ("Filename", "Top_left_lat", "Top_left_lon", "Bottom_right_lat", "Bottom_right_long")
CORNER_NAMES = ("top_left", "top_right", "bottom_right", "bottom_left")
