//! Language annotations: several training phrasings per task, different evaluation phrasings
//! (CALVIN evaluates with the first of its validation annotations), an unseen-phrasing set with
//! words the training data never uses, and Ego4D-style narrations for the video clips.

use crate::task::Task;
use crate::world::BlockColor;

/// Which set of phrasings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Phrasing {
    /// The training annotations.
    Train,
    /// The validation/evaluation annotations (different words and order, same meaning).
    Eval,
    /// Paraphrases with words absent from training (the unseen-language setting).
    Unseen,
}

fn fill(templates: &[&str], c: Option<BlockColor>) -> Vec<String> {
    templates
        .iter()
        .map(|t| t.replace("{c}", c.map_or("", |c| c.name())))
        .collect()
}

/// The phrasings of `task` in set `set` (never empty).
pub fn phrasings(task: Task, set: Phrasing) -> Vec<String> {
    use Phrasing::*;
    let c = task.block();
    let t: &[&str] = match (task, set) {
        (Task::MoveSliderLeft, Train) => &[
            "push the sliding door to the left",
            "slide the door to the left side",
            "move the sliding door left",
            "grasp the sliding door and push it to the left",
            "go move the door to the left",
            "take the handle of the sliding door and move it left",
            "pull the door handle to the left",
            "slide the sliding door all the way left",
        ],
        (Task::MoveSliderLeft, Eval) => &["grasp the door handle and slide it left"],
        (Task::MoveSliderLeft, Unseen) => &["shift the cabinet panel leftwards"],
        (Task::MoveSliderRight, Train) => &[
            "push the sliding door to the right",
            "slide the door to the right side",
            "move the sliding door right",
            "grasp the sliding door and push it to the right",
            "go move the door to the right",
            "take the handle of the sliding door and move it right",
            "pull the door handle to the right",
            "slide the sliding door all the way right",
        ],
        (Task::MoveSliderRight, Eval) => &["grasp the door handle and slide it right"],
        (Task::MoveSliderRight, Unseen) => &["shift the cabinet panel rightwards"],
        (Task::OpenDrawer, Train) => &[
            "open the drawer",
            "pull the drawer open",
            "pull out the drawer",
            "grasp the handle and pull the drawer open",
            "go open the drawer",
            "take the drawer handle and pull it out",
            "open the drawer by its handle",
            "slide the drawer open",
        ],
        (Task::OpenDrawer, Eval) => &["grasp the drawer handle and open it"],
        (Task::OpenDrawer, Unseen) => &["yank the cupboard tray outwards"],
        (Task::CloseDrawer, Train) => &[
            "close the drawer",
            "push the drawer shut",
            "push in the drawer",
            "grasp the handle and push the drawer shut",
            "go close the drawer",
            "take the drawer handle and push it in",
            "close the drawer by its handle",
            "slide the drawer shut",
        ],
        (Task::CloseDrawer, Eval) => &["grasp the drawer handle and close it"],
        (Task::CloseDrawer, Unseen) => &["shove the cupboard tray inwards"],
        (Task::TurnOnLed, Train) => &[
            "press the button to turn on the led",
            "turn on the green light",
            "switch on the led light",
            "press the green button",
            "go and press the button to switch the led on",
            "push down the button so the led turns on",
            "make the green led light up",
            "toggle the button to turn on the green led",
        ],
        (Task::TurnOnLed, Eval) => &["push the button to turn the led on"],
        (Task::TurnOnLed, Unseen) => &["illuminate the emerald lamp"],
        (Task::TurnOffLed, Train) => &[
            "press the button to turn off the led",
            "turn off the green light",
            "switch off the led light",
            "press the green button again",
            "go and press the button to switch the led off",
            "push down the button so the led turns off",
            "make the green led go dark",
            "toggle the button to turn off the green led",
        ],
        (Task::TurnOffLed, Eval) => &["push the button to turn the led off"],
        (Task::TurnOffLed, Unseen) => &["darken the emerald lamp"],
        (Task::TurnOnLightbulb, Train) => &[
            "move the switch up to turn on the lightbulb",
            "turn on the yellow light",
            "switch on the light bulb",
            "push the switch up",
            "go move the switch up and turn on the bulb",
            "grasp the switch and push it up",
            "make the yellow bulb light up",
            "flip the switch up so the light bulb turns on",
        ],
        (Task::TurnOnLightbulb, Eval) => &["slide the switch up to turn the bulb on"],
        (Task::TurnOnLightbulb, Unseen) => &["raise the lever so the lamp glows"],
        (Task::TurnOffLightbulb, Train) => &[
            "move the switch down to turn off the lightbulb",
            "turn off the yellow light",
            "switch off the light bulb",
            "push the switch down",
            "go move the switch down and turn off the bulb",
            "grasp the switch and push it down",
            "make the yellow bulb go dark",
            "flip the switch down so the light bulb turns off",
        ],
        (Task::TurnOffLightbulb, Eval) => &["slide the switch down to turn the bulb off"],
        (Task::TurnOffLightbulb, Unseen) => &["lower the lever so the lamp fades"],
        (Task::LiftBlock(_), Train) => &[
            "lift the {c} block",
            "pick up the {c} block from the table",
            "grasp the {c} block and lift it",
            "go pick up the {c} block",
            "take the {c} block and lift it up",
            "lift the {c} block off the table",
            "grab the {c} block and hold it up",
            "pick the {c} block up",
        ],
        (Task::LiftBlock(_), Eval) => &["lift up the {c} block from the table"],
        (Task::LiftBlock(_), Unseen) => &["hoist the {c} cube skywards"],
        (Task::PushBlockLeft(_), Train) => &[
            "push the {c} block to the left",
            "slide the {c} block left",
            "move the {c} block to the left",
            "go slide the {c} block to the left",
            "push the {c} block towards the left",
            "slide the {c} block over to the left side",
            "go move the {c} block left",
            "push left the {c} block",
        ],
        (Task::PushBlockLeft(_), Eval) => &["go push the {c} block left"],
        (Task::PushBlockLeft(_), Unseen) => &["nudge the {c} cube leftwards"],
        (Task::PushBlockRight(_), Train) => &[
            "push the {c} block to the right",
            "slide the {c} block right",
            "move the {c} block to the right",
            "go slide the {c} block to the right",
            "push the {c} block towards the right",
            "slide the {c} block over to the right side",
            "go move the {c} block right",
            "push right the {c} block",
        ],
        (Task::PushBlockRight(_), Eval) => &["go push the {c} block right"],
        (Task::PushBlockRight(_), Unseen) => &["nudge the {c} cube rightwards"],
        (Task::RotateBlockLeft(_), Train) => &[
            "rotate the {c} block to the left",
            "turn the {c} block left",
            "twist the {c} block to the left",
            "grasp the {c} block and turn it left",
            "go rotate the {c} block left",
            "take the {c} block and twist it to the left",
            "rotate left the {c} block",
            "grab the {c} block and rotate it to the left",
        ],
        (Task::RotateBlockLeft(_), Eval) => &["take the {c} block and rotate it left"],
        (Task::RotateBlockLeft(_), Unseen) => &["spin the {c} cube counterclockwise"],
        (Task::RotateBlockRight(_), Train) => &[
            "rotate the {c} block to the right",
            "turn the {c} block right",
            "twist the {c} block to the right",
            "grasp the {c} block and turn it right",
            "go rotate the {c} block right",
            "take the {c} block and twist it to the right",
            "rotate right the {c} block",
            "grab the {c} block and rotate it to the right",
        ],
        (Task::RotateBlockRight(_), Eval) => &["take the {c} block and rotate it right"],
        (Task::RotateBlockRight(_), Unseen) => &["spin the {c} cube clockwise"],
    };
    fill(t, c)
}

/// The instruction the evaluation gives for `task` (the first phrasing of the set, as CALVIN
/// takes the first validation annotation of each subtask).
pub fn instruction(task: Task, set: Phrasing) -> String {
    phrasings(task, set).swap_remove(0)
}

/// An Ego4D-style narration of someone doing `task` (`#C C ...`, the camera wearer's tag).
pub fn narration(task: Task, variant: usize) -> String {
    let c = task.block().map_or("", |c| c.name());
    let v: [String; 2] = match task {
        Task::MoveSliderLeft => [
            "#C C slides the door to the left".into(),
            "#C C pushes the sliding door left".into(),
        ],
        Task::MoveSliderRight => [
            "#C C slides the door to the right".into(),
            "#C C pushes the sliding door right".into(),
        ],
        Task::OpenDrawer => [
            "#C C opens the drawer".into(),
            "#C C pulls the drawer open".into(),
        ],
        Task::CloseDrawer => [
            "#C C closes the drawer".into(),
            "#C C pushes the drawer shut".into(),
        ],
        Task::TurnOnLed => [
            "#C C presses the button".into(),
            "#C C turns on the green light".into(),
        ],
        Task::TurnOffLed => [
            "#C C presses the button".into(),
            "#C C turns off the green light".into(),
        ],
        Task::TurnOnLightbulb => [
            "#C C moves the switch up".into(),
            "#C C turns on the light bulb".into(),
        ],
        Task::TurnOffLightbulb => [
            "#C C moves the switch down".into(),
            "#C C turns off the light bulb".into(),
        ],
        Task::LiftBlock(_) => [
            format!("#C C picks up the {c} block"),
            format!("#C C lifts the {c} block"),
        ],
        Task::PushBlockLeft(_) => [
            format!("#C C pushes the {c} block to the left"),
            format!("#C C slides the {c} block left"),
        ],
        Task::PushBlockRight(_) => [
            format!("#C C pushes the {c} block to the right"),
            format!("#C C slides the {c} block right"),
        ],
        Task::RotateBlockLeft(_) => [
            format!("#C C rotates the {c} block to the left"),
            format!("#C C turns the {c} block left"),
        ],
        Task::RotateBlockRight(_) => [
            format!("#C C rotates the {c} block to the right"),
            format!("#C C turns the {c} block right"),
        ],
    };
    v[variant % 2].clone()
}
