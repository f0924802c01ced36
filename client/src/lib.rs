//! lamp-client (to be written).
