//! import_dp (in progress)
