//! Plain wire values on the heap: zeroed allocation and byte views, for tests, tools
//! and anyone who needs a snapshot outside shared memory without a 150 KB stack value.

use std::alloc::{Layout, alloc_zeroed, handle_alloc_error};

use crate::wire::{
    DaemonStatus, PredictionHeader, PredictionSet, SceneHeader, SceneSnapshot, WireAgent,
    WireAgentPrediction, WireState,
};

/// A wire type for which every byte pattern is a valid value and which has no implicit
/// padding (checked by the size assertions below).
///
/// # Safety
/// Implement only for `#[repr(C)]` types made of integers, floats and arrays of them,
/// with every padding byte an explicit field.
pub unsafe trait Plain: Sized {}

// SAFETY: all of these are repr(C) integers, floats and arrays, padding explicit.
unsafe impl Plain for WireState {}
// SAFETY: as above.
unsafe impl Plain for WireAgent {}
// SAFETY: as above.
unsafe impl Plain for SceneHeader {}
// SAFETY: as above.
unsafe impl Plain for SceneSnapshot {}
// SAFETY: as above.
unsafe impl Plain for PredictionHeader {}
// SAFETY: as above.
unsafe impl Plain for WireAgentPrediction {}
// SAFETY: as above.
unsafe impl Plain for PredictionSet {}
// SAFETY: as above.
unsafe impl Plain for DaemonStatus {}

// No implicit padding: each size is the sum of its fields.
const _: () = assert!(core::mem::size_of::<WireState>() == 24);
const _: () = assert!(core::mem::size_of::<WireAgent>() == 16 + 24 * crate::HISTORY_STEPS);
const _: () = assert!(core::mem::size_of::<SceneHeader>() == 40);
const _: () = assert!(
    core::mem::size_of::<SceneSnapshot>()
        == 40 + crate::MAX_AGENTS * (16 + 24 * crate::HISTORY_STEPS)
);
const _: () = assert!(core::mem::size_of::<PredictionHeader>() == 96);
const _: () = assert!(
    core::mem::size_of::<WireAgentPrediction>()
        == 16 + 4 * crate::MODES + 8 * crate::MODES * crate::FUTURE_STEPS
);
const _: () = assert!(
    core::mem::size_of::<PredictionSet>()
        == 96 + crate::MAX_AGENTS * core::mem::size_of::<WireAgentPrediction>()
);
const _: () = assert!(core::mem::size_of::<DaemonStatus>() == 176);

/// A zeroed `T` on the heap (all zeros is a valid value of every [`Plain`] type).
pub fn zeroed_box<T: Plain>() -> Box<T> {
    let layout = Layout::new::<T>();
    // SAFETY: the wire types are not zero-sized; all-zero bytes are a valid `T` (Plain);
    // the pointer comes from the global allocator with `T`'s layout, as Box requires.
    unsafe {
        let ptr = alloc_zeroed(layout) as *mut T;
        if ptr.is_null() {
            handle_alloc_error(layout);
        }
        Box::from_raw(ptr)
    }
}

/// The bytes of a plain value.
pub fn bytes<T: Plain>(value: &T) -> &[u8] {
    // SAFETY: `T` has no implicit padding, so every byte is initialised.
    unsafe { core::slice::from_raw_parts(value as *const T as *const u8, size_of::<T>()) }
}

/// The bytes of a plain value, writable: any bytes written leave a valid `T`.
pub fn bytes_mut<T: Plain>(value: &mut T) -> &mut [u8] {
    // SAFETY: as in `bytes`, and every byte pattern is a valid `T`.
    unsafe { core::slice::from_raw_parts_mut(value as *mut T as *mut u8, size_of::<T>()) }
}

/// The states of a history as plain 32-bit words, [`STATE_WORDS`] per state (x, y,
/// heading, vx, vy as float bits, then the `valid` byte and padding), for checks that
/// run over them in one vectorisable pass.
pub(crate) fn state_words(
    history: &[WireState; crate::HISTORY_STEPS],
) -> &[u32; crate::HISTORY_STEPS * STATE_WORDS] {
    // SAFETY: `WireState` is repr(C), 24 bytes of 4-byte-aligned fields with no implicit
    // padding (asserted above), so the array is `HISTORY_STEPS * 6` initialised words at
    // an address aligned for u32; every bit pattern is a valid u32.
    unsafe { &*(history as *const [WireState; crate::HISTORY_STEPS]).cast() }
}

/// Words (4 bytes) per [`WireState`].
const STATE_WORDS: usize = 6;
const _: () = assert!(core::mem::size_of::<WireState>() == 4 * STATE_WORDS);
const _: () = assert!(core::mem::align_of::<WireState>() == core::mem::align_of::<u32>());

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zeroed_boxes_are_zero_and_writable() {
        let mut b = zeroed_box::<SceneSnapshot>();
        assert!(bytes(&*b).iter().all(|&x| x == 0));
        bytes_mut(&mut *b)[0] = 3;
        assert_eq!(b.header.sequence, 3);
    }
}
