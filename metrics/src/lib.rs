//! lamp-metrics (to be written).
