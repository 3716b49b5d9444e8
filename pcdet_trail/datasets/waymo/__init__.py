"""Waymo Open Dataset in OpenPCDet's processed layout (`waymo_processed_data_v0_5_0/<sequence>/`)."""
