//! The terminal keyboard: raw-mode key presses read on their own thread.
//!
//! [`Keyboard::start`] puts the terminal in raw mode (keys arrive one by one, unechoed;
//! output still goes line by line) and reads key presses on a thread of its own into a
//! channel, so the host loop never blocks on the terminal. Dropping the handle stops the
//! thread and restores the terminal; a panic restores it too (a panic hook installed
//! once). Without a terminal on stdin it fails at once rather than wait for keys that
//! cannot come.

use crate::event::{InputEvent, Key};
use crossterm::event::{self, Event, KeyCode, KeyEvent, KeyEventKind, KeyModifiers};
use std::io::IsTerminal;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::thread::JoinHandle;
use std::time::Duration;

/// Why an input device could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// stdin is not a terminal: no keys can be read.
    #[error(
        "stdin is not a terminal: the keyboard operator needs one (for tests and automation, \
         `--operator script:FILE`)"
    )]
    NotATerminal,
    /// The terminal refused raw mode.
    #[error("terminal: {0}")]
    Terminal(#[from] std::io::Error),
    /// No gamepad: the library failed, or none is connected.
    #[error("gamepad: {0}")]
    Gamepad(String),
}

/// The running keyboard reader.
pub struct Keyboard {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// Restores the terminal before the default panic message, once installed.
fn install_panic_hook() {
    static HOOK: std::sync::Once = std::sync::Once::new();
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            let _ = crossterm::terminal::disable_raw_mode();
            previous(info);
        }));
    });
}

/// Raw mode turns off output processing: turns it back on (newline starts a line).
fn keep_output_processing() -> std::io::Result<()> {
    use rustix::termios::{OptionalActions, OutputModes, tcgetattr, tcsetattr};
    let stdin = std::io::stdin();
    let mut modes = tcgetattr(&stdin)?;
    modes.output_modes |= OutputModes::OPOST | OutputModes::ONLCR;
    tcsetattr(&stdin, OptionalActions::Now, &modes)?;
    Ok(())
}

/// The key a terminal key event stands for (`None`: not one the mapping names).
pub fn key_of(event: &KeyEvent) -> Option<Key> {
    if event.kind == KeyEventKind::Release {
        return None;
    }
    match event.code {
        KeyCode::Char('c') if event.modifiers.contains(KeyModifiers::CONTROL) => {
            Some(Key::Interrupt)
        }
        KeyCode::Char(c) => Some(Key::Char(c.to_ascii_lowercase())),
        KeyCode::Enter => Some(Key::Enter),
        KeyCode::Esc => Some(Key::Esc),
        KeyCode::Backspace => Some(Key::Backspace),
        KeyCode::Tab => Some(Key::Tab),
        _ => None,
    }
}

impl Keyboard {
    /// Raw mode on, and a thread sending each key press to `events`.
    pub fn start(events: Sender<InputEvent>) -> Result<Self, DeviceError> {
        if !std::io::stdin().is_terminal() {
            return Err(DeviceError::NotATerminal);
        }
        install_panic_hook();
        crossterm::terminal::enable_raw_mode()?;
        if let Err(e) = keep_output_processing() {
            let _ = crossterm::terminal::disable_raw_mode();
            return Err(e.into());
        }
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        let thread = std::thread::spawn(move || {
            while !flag.load(Ordering::Relaxed) {
                match event::poll(Duration::from_millis(50)) {
                    Ok(false) => {}
                    Ok(true) => match event::read() {
                        Ok(Event::Key(k)) => {
                            if let Some(key) = key_of(&k)
                                && events.send(InputEvent::Key(key)).is_err()
                            {
                                break;
                            }
                        }
                        Ok(_) => {}
                        Err(_) => break,
                    },
                    Err(_) => break,
                }
            }
        });
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for Keyboard {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let _ = crossterm::terminal::disable_raw_mode();
    }
}
