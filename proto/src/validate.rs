//! Action validation at the boundary: done once per request, before the env is touched, so a bad
//! action changes nothing.

use crate::error::{Error, Result};
use crate::space::{Space, Violation};
use crate::tensor::Tensor;
use crate::value::Value;

/// What to do with an action outside the Box bounds (NaN/Inf, dtype and shape errors are always
/// rejected).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ActionBounds {
    /// Reject with INVALID_ARGUMENT.
    #[default]
    Reject,
    /// Clip into the bounds and step.
    Clip,
}

/// Checks `action` against `space` exactly. Returns the action to apply and whether it was
/// clipped. Errors say what was wrong and what the space expects.
pub fn check_action(space: &Space, action: Value, policy: ActionBounds) -> Result<(Value, bool)> {
    match space.check_exact(&action) {
        Ok(()) => Ok((action, false)),
        Err(Violation::OutOfBounds(_)) if policy == ActionBounds::Clip => Ok((clip(space, action)?, true)),
        Err(v) => Err(Error::InvalidAction(format!(
            "{}; the action space is {space}{}",
            v.message(),
            if matches!(v, Violation::OutOfBounds(_)) {
                " and this server rejects out-of-bounds actions (serve with --action-bounds clip to clip them)"
            } else {
                ""
            }
        ))),
    }
}

/// Clips every Box (also nested in Dict/Tuple) of `value` into its bounds.
fn clip(space: &Space, value: Value) -> Result<Value> {
    Ok(match (space, value) {
        (Space::Box(b), Value::Tensor(t)) => {
            let mut x = t.to_f64();
            for ((v, l), h) in x.iter_mut().zip(b.low()).zip(b.high()) {
                *v = v.clamp(*l, *h);
            }
            Value::Tensor(Tensor::from_f64(b.dtype(), b.shape().to_vec(), &x)?)
        }
        (Space::Dict(items), Value::Dict(d)) => Value::Dict(
            d.into_entries()
                .into_iter()
                .map(|(k, v)| {
                    let s = &items.iter().find(|(n, _)| *n == k).expect("checked").1;
                    clip(s, v).map(|v| (k, v))
                })
                .collect::<Result<_>>()?,
        ),
        (Space::Tuple(items), Value::Tuple(v)) => {
            Value::Tuple(items.iter().zip(v).map(|(s, v)| clip(s, v)).collect::<Result<_>>()?)
        }
        (_, v) => v,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dtype::DType;

    #[test]
    fn reject_or_clip() {
        let s = Space::box_uniform(DType::Float32, vec![2], -1.0, 1.0).unwrap();
        let a = Value::vector(&[0.5f32, 3.0]);
        let e = check_action(&s, a.clone(), ActionBounds::Reject).unwrap_err();
        assert_eq!(
            e.to_string(),
            "invalid action: element 1 = 3 is above high = 1; the action space is \
            Box(-1.0, 1.0, (2,), float32) and this server rejects out-of-bounds actions \
            (serve with --action-bounds clip to clip them)"
        );
        let (c, clipped) = check_action(&s, a, ActionBounds::Clip).unwrap();
        assert!(clipped);
        assert_eq!(c, Value::vector(&[0.5f32, 1.0]));
        // NaN is never clipped into range.
        assert!(check_action(&s, Value::vector(&[f32::NAN, 0.0]), ActionBounds::Clip).is_err());
        let e = check_action(&s, Value::vector(&[0.5f64, 0.0]), ActionBounds::Clip).unwrap_err();
        assert!(e.to_string().contains("dtype is float64, expected float32"), "{e}");
    }
}
