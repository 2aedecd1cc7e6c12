//! Build compatibility: two processes whose message layouts differ must refuse
//! to talk instead of reading each other's bytes as garbage.
//!
//! iceoryx2 0.10 refuses to open a publish-subscribe service unless the
//! payload's type name, size and alignment equal the creator's
//! (`MessageTypeDetails::is_compatible_to`). Size and alignment alone miss a
//! reordered field, so every message's type name ends in
//! [`crate::PROTOCOL_FINGERPRINT`] (messages.rs, beside the messages it
//! hashes): a hash of [`LAYOUT_REVISION`] and, for every
//! message type, its name, size, alignment and the name and offset of each
//! field. Any change to any message changes every type name, and iceoryx2's
//! open fails with `IncompatibleTypes`, which [`crate::qos`] turns into
//! [`crate::ProtocolError::IncompatibleBuild`].

/// Bump when a field keeps its name, offset and type but changes meaning
/// (units, normalisation, enum values): the one change the layout hash cannot see.
pub const LAYOUT_REVISION: u64 = 2;

pub(crate) const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

pub(crate) const fn fnv(mut h: u64, bytes: &[u8]) -> u64 {
    let mut i = 0;
    while i < bytes.len() {
        h ^= bytes[i] as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
        i += 1;
    }
    h
}

pub(crate) const fn fnv_u64(h: u64, value: u64) -> u64 {
    fnv(h, &value.to_le_bytes())
}

/// `base` followed by the 16 lower-case hex digits of `fingerprint`; `N` must be `base.len() + 16`.
pub(crate) const fn versioned_name<const N: usize>(base: &str, fingerprint: u64) -> [u8; N] {
    assert!(N == base.len() + 16);
    let mut out = [0u8; N];
    let b = base.as_bytes();
    let mut i = 0;
    while i < b.len() {
        out[i] = b[i];
        i += 1;
    }
    let mut d = 0;
    while d < 16 {
        let nibble = ((fingerprint >> (60 - 4 * d)) & 0xf) as u8;
        out[b.len() + d] = if nibble < 10 {
            b'0' + nibble
        } else {
            b'a' + nibble - 10
        };
        d += 1;
    }
    out
}

/// Gives a `#[repr(C)]` type its `LAYOUT_HASH` (name, size, alignment, each
/// listed field's name and offset). List every field: the hash only sees what is listed.
macro_rules! layout_hash {
    ($ty:ident { $($field:ident),* $(,)? }) => {
        impl $ty {
            pub(crate) const LAYOUT_HASH: u64 = {
                use $crate::version::{fnv, fnv_u64, FNV_OFFSET};
                let mut h = fnv(FNV_OFFSET, stringify!($ty).as_bytes());
                h = fnv_u64(h, core::mem::size_of::<$ty>() as u64);
                h = fnv_u64(h, core::mem::align_of::<$ty>() as u64);
                $(
                    h = fnv(h, stringify!($field).as_bytes());
                    h = fnv_u64(h, core::mem::offset_of!($ty, $field) as u64);
                )*
                h
            };
        }
    };
}

/// What `#[derive(ZeroCopySend)]` does (every field must be `ZeroCopySend`),
/// plus a type name that carries `PROTOCOL_FINGERPRINT` (the one in scope
/// where it is used: messages.rs), which the derive's literal
/// `#[type_name("...")]` cannot.
macro_rules! zero_copy_message {
    ($ty:ident { $($field:ident),* $(,)? }) => {
        layout_hash!($ty { $($field),* });

        // SAFETY: `$ty` is `#[repr(C)]`, holds only plain numbers and arrays of
        // them (checked by `__is_zero_copy_send` below: every field must be
        // `ZeroCopySend`), no pointers, so it is valid at any address in any process.
        unsafe impl iceoryx2::prelude::ZeroCopySend for $ty {
            unsafe fn type_name() -> &'static str {
                const BASE: &str = concat!("pd_protocol::", stringify!($ty), "@");
                const LEN: usize = BASE.len() + 16;
                static NAME: [u8; LEN] =
                    $crate::version::versioned_name::<LEN>(BASE, PROTOCOL_FINGERPRINT);
                match core::str::from_utf8(&NAME) {
                    Ok(name) => name,
                    Err(_) => unreachable!(),
                }
            }

            fn __is_zero_copy_send(&self) {
                $( iceoryx2::prelude::ZeroCopySend::__is_zero_copy_send(&self.$field); )*
            }
        }
    };
}

pub(crate) use {layout_hash, zero_copy_message};

/// The iceoryx2 type name of `T` as this build registers it.
pub fn type_name_of<T: iceoryx2::prelude::ZeroCopySend>() -> &'static str {
    // SAFETY: `type_name` has no preconditions; it is `unsafe` in iceoryx2
    // only because a wrong name would let mismatched types connect.
    unsafe { <T as iceoryx2::prelude::ZeroCopySend>::type_name() }
}
