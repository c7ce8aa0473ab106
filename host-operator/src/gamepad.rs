//! A gamepad through gilrs, read on its own thread.
//!
//! The thread opens gilrs itself (its context stays on the thread that made it), says
//! whether a gamepad is connected, and then sends every button press and release and
//! every axis move to the channel as an [`InputEvent`]; a disconnect is
//! [`InputEvent::GamepadLost`] (the mapping then releases the dead-man button).

use crate::event::{Axis, Button, InputEvent};
use crate::keyboard::DeviceError;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Sender};
use std::thread::JoinHandle;
use std::time::Duration;

/// The running gamepad reader.
pub struct Gamepad {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    name: String,
}

fn button_of(b: gilrs::Button) -> Option<Button> {
    format!("{b:?}").parse().ok()
}

fn axis_of(a: gilrs::Axis) -> Option<Axis> {
    format!("{a:?}").parse().ok()
}

/// The event a gilrs event stands for (`None`: one the mapping does not use).
fn event_of(event: gilrs::EventType) -> Option<InputEvent> {
    use gilrs::EventType;
    match event {
        EventType::ButtonPressed(b, _) => Some(InputEvent::Button {
            button: button_of(b)?,
            pressed: true,
        }),
        EventType::ButtonReleased(b, _) => Some(InputEvent::Button {
            button: button_of(b)?,
            pressed: false,
        }),
        EventType::AxisChanged(a, value, _) => Some(InputEvent::Axis {
            axis: axis_of(a)?,
            value,
        }),
        EventType::Disconnected => Some(InputEvent::GamepadLost),
        _ => None,
    }
}

impl Gamepad {
    /// Opens the first connected gamepad and a thread sending its events to `events`.
    pub fn start(events: Sender<InputEvent>) -> Result<Self, DeviceError> {
        let (told, hear) = mpsc::channel::<Result<String, String>>();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            let mut gilrs = match gilrs::Gilrs::new() {
                Ok(g) => g,
                Err(e) => {
                    let _ = told.send(Err(e.to_string()));
                    return;
                }
            };
            let Some(name) = gilrs.gamepads().next().map(|(_, p)| p.name().to_owned()) else {
                let _ = told.send(Err("none connected".to_owned()));
                return;
            };
            let _ = told.send(Ok(name));
            while !flag.load(Ordering::Relaxed) {
                if let Some(e) = gilrs.next_event_blocking(Some(Duration::from_millis(50)))
                    && let Some(event) = event_of(e.event)
                    && events.send(event).is_err()
                {
                    break;
                }
            }
        });
        let name = match hear.recv_timeout(Duration::from_secs(5)) {
            Ok(Ok(name)) => name,
            Ok(Err(why)) => {
                let _ = thread.join();
                return Err(DeviceError::Gamepad(why));
            }
            Err(_) => {
                stop.store(true, Ordering::Relaxed);
                return Err(DeviceError::Gamepad("it did not open in 5 s".to_owned()));
            }
        };
        Ok(Self {
            stop,
            thread: Some(thread),
            name,
        })
    }

    /// The gamepad's name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

impl Drop for Gamepad {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gilrs_names_are_the_mapping_names() {
        assert_eq!(
            button_of(gilrs::Button::LeftTrigger),
            Some(Button::LeftTrigger)
        );
        assert_eq!(button_of(gilrs::Button::DPadRight), Some(Button::DPadRight));
        assert_eq!(button_of(gilrs::Button::Unknown), None);
        assert_eq!(axis_of(gilrs::Axis::RightStickY), Some(Axis::RightStickY));
        assert_eq!(axis_of(gilrs::Axis::Unknown), None);
        for b in Button::ALL {
            assert_eq!(format!("{b}"), b.name());
        }
    }
}
