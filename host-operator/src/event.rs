//! What a device says, device-independent: keys, gamepad buttons and axes.
//!
//! The keyboard and gamepad threads translate their devices' events into [`InputEvent`]s,
//! a script names them in text, and one [`crate::Mapper`] turns them into interventions,
//! outcomes and aborts, whoever produced them.

use core::fmt;
use core::str::FromStr;
use serde::Deserialize;

/// A key of the terminal keyboard.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
#[serde(try_from = "String")]
pub enum Key {
    /// A character key (letters are lower case; `space` is `' '`).
    Char(char),
    /// Enter (Return).
    Enter,
    /// Escape.
    Esc,
    /// Backspace.
    Backspace,
    /// Tab.
    Tab,
    /// Ctrl-C: in raw mode the terminal sends no signal, so it arrives as a key.
    Interrupt,
}

/// A key name the mapping does not know.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown key `{0}` (a single character, or one of enter, esc, backspace, tab, space, ctrl-c)"
)]
pub struct UnknownKey(pub String);

impl FromStr for Key {
    type Err = UnknownKey;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.to_ascii_lowercase();
        Ok(match lower.as_str() {
            "enter" | "return" => Self::Enter,
            "esc" | "escape" => Self::Esc,
            "backspace" => Self::Backspace,
            "tab" => Self::Tab,
            "space" => Self::Char(' '),
            "ctrl-c" => Self::Interrupt,
            _ => {
                let mut chars = s.chars();
                match (chars.next(), chars.next()) {
                    (Some(c), None) if !c.is_control() => Self::Char(c.to_ascii_lowercase()),
                    _ => return Err(UnknownKey(s.to_owned())),
                }
            }
        })
    }
}

impl TryFrom<String> for Key {
    type Error = UnknownKey;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Char(' ') => f.write_str("space"),
            Self::Char(c) => write!(f, "{c}"),
            Self::Enter => f.write_str("enter"),
            Self::Esc => f.write_str("esc"),
            Self::Backspace => f.write_str("backspace"),
            Self::Tab => f.write_str("tab"),
            Self::Interrupt => f.write_str("ctrl-c"),
        }
    }
}

macro_rules! named_enum {
    ($(#[$meta:meta])* $name:ident, $what:literal, [$($(#[$vmeta:meta])* $variant:ident),* $(,)?]) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Deserialize)]
        pub enum $name {
            $($(#[$vmeta])* $variant,)*
        }

        impl $name {
            /// Every value, in declaration order.
            pub const ALL: &'static [Self] = &[$(Self::$variant,)*];

            /// Its name (as in the mapping file and scripts).
            pub fn name(self) -> &'static str {
                match self {
                    $(Self::$variant => stringify!($variant),)*
                }
            }

            /// Its position in [`Self::ALL`].
            pub fn index(self) -> usize {
                Self::ALL.iter().position(|x| *x == self).unwrap_or(0)
            }
        }

        impl FromStr for $name {
            type Err = UnknownName;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Self::ALL
                    .iter()
                    .copied()
                    .find(|x| x.name() == s)
                    .ok_or_else(|| UnknownName { what: $what, name: s.to_owned() })
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

/// A button or axis name the mapping does not know.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown gamepad {what} `{name}`")]
pub struct UnknownName {
    /// `button` or `axis`.
    pub what: &'static str,
    /// The name given.
    pub name: String,
}

named_enum!(
    /// A gamepad button, by its place on a standard pad (the names gilrs uses).
    Button,
    "button",
    [
        /// Bottom face button (A on Xbox pads, cross on PlayStation pads).
        South,
        /// Right face button.
        East,
        /// Top face button.
        North,
        /// Left face button.
        West,
        /// Extra face button C.
        C,
        /// Extra face button Z.
        Z,
        /// Left shoulder button (L1).
        LeftTrigger,
        /// Left trigger (L2).
        LeftTrigger2,
        /// Right shoulder button (R1).
        RightTrigger,
        /// Right trigger (R2).
        RightTrigger2,
        /// Select / back.
        Select,
        /// Start.
        Start,
        /// Mode / home.
        Mode,
        /// Left stick pressed.
        LeftThumb,
        /// Right stick pressed.
        RightThumb,
        /// D-pad up.
        DPadUp,
        /// D-pad down.
        DPadDown,
        /// D-pad left.
        DPadLeft,
        /// D-pad right.
        DPadRight,
    ]
);

named_enum!(
    /// A gamepad axis, in `[-1, 1]` (the names gilrs uses).
    Axis,
    "axis",
    [
        /// Left stick, right positive.
        LeftStickX,
        /// Left stick, up positive.
        LeftStickY,
        /// Left analog trigger or third axis.
        LeftZ,
        /// Right stick, right positive.
        RightStickX,
        /// Right stick, up positive.
        RightStickY,
        /// Right analog trigger or third axis.
        RightZ,
        /// D-pad as an axis, right positive.
        DPadX,
        /// D-pad as an axis, up positive.
        DPadY,
    ]
);

/// Number of axes ([`Axis::ALL`]).
pub const AXES: usize = 8;

/// One input, from whichever device.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InputEvent {
    /// A key was pressed.
    Key(Key),
    /// A gamepad button was pressed (`true`) or released.
    Button {
        /// Which.
        button: Button,
        /// Pressed or released.
        pressed: bool,
    },
    /// A gamepad axis moved to `value` (untrusted: checked by the mapping).
    Axis {
        /// Which.
        axis: Axis,
        /// Where it is now.
        value: f32,
    },
    /// The gamepad went away: every button counts as released, every axis as centred.
    GamepadLost,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_errors() {
        assert_eq!(Axis::ALL.len(), AXES);
        for a in Axis::ALL {
            assert_eq!(a.name().parse::<Axis>(), Ok(*a));
        }
        for b in Button::ALL {
            assert_eq!(b.name().parse::<Button>(), Ok(*b));
        }
        assert!("LeftStick".parse::<Axis>().is_err());
        assert_eq!("S".parse::<Key>(), Ok(Key::Char('s')));
        assert_eq!("Enter".parse::<Key>(), Ok(Key::Enter));
        assert_eq!("space".parse::<Key>(), Ok(Key::Char(' ')));
        assert!("sf".parse::<Key>().is_err());
        assert!("".parse::<Key>().is_err());
        assert_eq!(Key::Char(' ').to_string(), "space");
    }
}
