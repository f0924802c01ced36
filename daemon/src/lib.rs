//! lamp-daemon library (to be written).
