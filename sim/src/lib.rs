//! lamp-sim (to be written).
