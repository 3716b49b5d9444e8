"""Users' own data: OpenPCDet's `CustomDataset` layout (`points/`, `labels/`, `ImageSets/`) and readers for
`.npy` / `.bin` / `.pcd` / `.las` scans (`point_readers`)."""
