//! [`Seed`]: a reset seed as Gymnasium takes it, any non-negative integer.
//!
//! Rust envs seed 64-bit RNGs; a Python env's `np_random` takes any non-negative int (NumPy's
//! `SeedSequence` hashes all of its bits). The wire carries seeds below 2**64 as `uint64` and
//! larger ones as their unsigned little-endian bytes (`wide_seed`), which
//! [`crate::Env::reset_wide_seed`] receives.

use crate::error::{Error, Result};

/// A non-negative integer seed.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Seed {
    /// Below 2**64.
    U64(u64),
    /// 2**64 or more: unsigned little-endian bytes, without trailing zero bytes (so at least 9).
    Wide(Vec<u8>),
}

impl Seed {
    /// From unsigned little-endian bytes of any length (trailing zeros allowed).
    pub fn from_le_bytes(bytes: &[u8]) -> Seed {
        let len = bytes.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
        let bytes = &bytes[..len];
        if len <= 8 {
            let mut le = [0u8; 8];
            le[..len].copy_from_slice(bytes);
            Seed::U64(u64::from_le_bytes(le))
        } else {
            Seed::Wide(bytes.to_vec())
        }
    }

    /// The unsigned little-endian bytes, without trailing zeros (empty for 0).
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match self {
            Seed::U64(n) => {
                let b = n.to_le_bytes();
                let len = b.iter().rposition(|&x| x != 0).map_or(0, |i| i + 1);
                b[..len].to_vec()
            }
            Seed::Wide(b) => b.clone(),
        }
    }

    /// `self + i`, exactly (Gymnasium seeds instance `i` of a vector env with `seed + i`).
    pub fn plus(&self, i: u64) -> Seed {
        match self {
            Seed::U64(n) => match n.checked_add(i) {
                Some(s) => Seed::U64(s),
                None => Seed::Wide(add(&n.to_le_bytes(), i)),
            },
            Seed::Wide(b) => Seed::Wide(add(b, i)),
        }
    }

    /// The seed of a request's `seed` (`uint64`) and `wide_seed` (bytes) fields: at most one
    /// may be set.
    pub fn from_fields(seed: Option<u64>, wide: &[u8], what: &str) -> Result<Option<Seed>> {
        match (seed, wide.is_empty()) {
            (Some(_), false) => Err(Error::InvalidArgument(format!(
                "{what} sets both seed and wide_seed; set seed below 2**64, wide_seed from 2**64 on"
            ))),
            (Some(s), true) => Ok(Some(Seed::U64(s))),
            (None, false) => Ok(Some(Seed::from_le_bytes(wide))),
            (None, true) => Ok(None),
        }
    }
}

/// Little-endian `bytes + i`, growing by a byte on a carry out of the top.
fn add(bytes: &[u8], i: u64) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let mut carry = i as u128;
    for b in out.iter_mut() {
        if carry == 0 {
            break;
        }
        let s = *b as u128 + (carry & 0xFF);
        *b = s as u8;
        carry = (carry >> 8) + (s >> 8);
    }
    while carry > 0 {
        out.push(carry as u8);
        carry >>= 8;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn big(n: u128) -> Seed {
        Seed::from_le_bytes(&n.to_le_bytes())
    }

    #[test]
    fn bytes_round_trip_and_small_values_are_u64() {
        assert_eq!(Seed::from_le_bytes(&[]), Seed::U64(0));
        assert_eq!(Seed::from_le_bytes(&[5, 0, 0, 0, 0, 0, 0, 0, 0, 0]), Seed::U64(5));
        assert_eq!(big(u64::MAX as u128), Seed::U64(u64::MAX));
        let two64 = big(1u128 << 64);
        assert_eq!(two64, Seed::Wide(vec![0, 0, 0, 0, 0, 0, 0, 0, 1]));
        assert_eq!(Seed::from_le_bytes(&two64.to_le_bytes()), two64);
        assert_eq!(Seed::U64(0x0102).to_le_bytes(), vec![2, 1]);
    }

    #[test]
    fn plus_is_exact_across_the_u64_boundary_and_carries() {
        for (n, i) in
            [(u64::MAX as u128 - 2, 5u64), ((1u128 << 64) + 7, 3), ((1u128 << 100) - 1, 1), (u128::MAX >> 8, u64::MAX)]
        {
            assert_eq!(big(n).plus(i), big(n + i as u128), "{n} + {i}");
        }
        assert_eq!(Seed::U64(3).plus(4), Seed::U64(7));
    }

    #[test]
    fn at_most_one_field_is_set() {
        assert_eq!(Seed::from_fields(None, &[], "reset").unwrap(), None);
        assert_eq!(Seed::from_fields(Some(3), &[], "reset").unwrap(), Some(Seed::U64(3)));
        let e = Seed::from_fields(Some(3), &[1], "reset").unwrap_err();
        assert!(e.message().contains("both seed and wide_seed"), "{e}");
    }
}
