"""InstructionRouter with the real all-MiniLM-L6-v2 and the shipped WordNet, on LIBERO and three other catalogs."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("sentence_transformers")

from benchmarks.difflib_router import DifflibRouter  # noqa: E402
from manager import InstructionRouter  # noqa: E402
from manager.errors import ConfigError  # noqa: E402
from manager.router import EmbeddingStore, Lexicon, RouteResult, get_encoder, resolve_model_path  # noqa: E402
from manager.router.alignment import _contrasts  # noqa: E402
from manager.router.wordnet import get_wordnet  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "manager" / "data" / "routing_eval.json"
TABLETOP = DATA.with_name("routing_eval_tabletop.json")


@pytest.fixture(scope="module")
def data() -> dict:
    return json.loads(DATA.read_text())


@pytest.fixture(scope="module")
def catalog(data: dict) -> list[str]:
    return [t["instruction"] for t in data["catalog"]]


@pytest.fixture(scope="module")
def router(catalog: list[str]) -> InstructionRouter:
    """The default router: general English, WordNet and the catalog's own contrasts."""
    torch.set_num_threads(1)
    return InstructionRouter.from_instructions(catalog, cache_dir=False)


@pytest.fixture(scope="module")
def lexicon_router(catalog: list[str]) -> InstructionRouter:
    """The LIBERO lexicon, as tuned (threshold 0.75): the option the default replaced."""
    torch.set_num_threads(1)
    return InstructionRouter.from_instructions(catalog, threshold=0.75, margin=0.03, lexicon=Lexicon(), cache_dir=False)


@functools.cache
def _router(catalog: tuple[str, ...]) -> InstructionRouter:
    """One router per catalog for the whole module: the tables route many texts over a few catalogs."""
    torch.set_num_threads(1)
    return InstructionRouter.from_instructions(list(catalog), cache_dir=False)


def _route(catalog: list[str], text: str) -> RouteResult:
    return _router(tuple(catalog)).route(text)


@pytest.fixture(scope="module")
def tabletop() -> InstructionRouter:
    torch.set_num_threads(1)
    return InstructionRouter.from_instructions(
        [t["instruction"] for t in json.loads(TABLETOP.read_text())["catalog"]], cache_dir=False
    )


def test_exact_match_after_normalization(router: InstructionRouter) -> None:
    r = router.route("  Put the BOWL on the plate. ")
    assert (r.instruction, r.method, r.score) == ("put the bowl on the plate", "exact", 1.0)


def test_paraphrase_routes_by_embedding_with_runner_up(router: InstructionRouter) -> None:
    r = router.route("grab the black bowl beside the ramekin and put it on the plate")
    assert r.method == "embedding"
    assert r.instruction == "pick up the black bowl next to the ramekin and place it on the plate"
    assert r.score is not None and r.score >= router.threshold
    assert r.runner_up is not None and r.runner_up != r.instruction and r.runner_up_score is not None
    # The runner-up is the best other candidate by cosine; here it even scores higher, and
    # the reason says which word rules it out.
    if r.runner_up_score > r.score:
        assert "ruled out" in r.reason and "ramekin" in r.reason


def test_typo_is_corrected_before_embedding(router: InstructionRouter) -> None:
    r = router.route("turn on the stvoe")
    assert r.instruction == "turn on the stove"
    assert "'stvoe'->'stove'" in r.reason


@pytest.mark.parametrize(
    ("text", "word"),
    [
        # the closest task has the bowl *on the stove*; the query's "next to (the plate)" rules it out
        ("pick up the black bowl next to the plate and place it on the stove", "near"),
        ("close the middle drawer of the cabinet", "close"),
        ("pick up the book and place it in the front compartment of the caddy", "front"),
        ("take both moka pots off the stove", "off"),
        # a colour the catalog never uses is another object, not a detail to ignore
        ("pick up the red bowl and place it on the plate", "red"),
    ],
)
def test_near_miss_abstains_and_names_the_word(router: InstructionRouter, text: str, word: str) -> None:
    r = router.route(text)
    assert r.instruction is None and r.method == "none"
    assert f"'{word}'" in r.reason
    assert r.candidate is not None  # the closest instruction is still reported


@pytest.mark.parametrize(
    ("text", "word"),
    [
        ("pick up the black bowl next to the plate and place it on the stove", "next"),
        ("take both moka pots off the stove", "off"),
    ],
)
def test_the_libero_lexicon_stays_an_option(lexicon_router: InstructionRouter, text: str, word: str) -> None:
    r = lexicon_router.route(text)
    assert r.instruction is None and f"'{word}'" in r.reason
    ok = lexicon_router.route("grab the black bowl beside the ramekin and put it on the plate")
    assert ok.instruction == "pick up the black bowl next to the ramekin and place it on the plate"


@pytest.mark.parametrize(
    ("text", "expected", "evidence"),
    [
        # the phrasings a user reported falling back to the base model with a LIBERO lexicon
        ("take the red block out of the drawer", "lift the red block from the drawer", "'take'='lift'"),
        ("turn the lightbulb on", "turn on the light bulb", "'lightbulb'='light bulb'"),
        ("switch on the LED", "turn on the LED", "'switch'='turn'"),
        ("push the red cube to the left", "push the red block to the left", "'cube'='block' (WordNet synonym)"),
        ("spin the red block to the right", "rotate the red block to the right", "'spin'='rotate' (WordNet hyponym)"),
        ("put the block you are holding in the drawer", "store the grasped block in the drawer", "'holding'='grasped'"),
        # what a robot says of the object in its gripper
        ("put the block you grabbed into the cabinet", "store the grasped block in the cabinet", "'holding'='grasped'"),
        ("stash the block you've got in the cabinet", "store the grasped block in the cabinet", "'holding'='grasped'"),
        # a count of what the candidate names in the plural without one
        ("stack the two blocks", "stack the blocks", "a count of what the candidate names in the plural"),
    ],
)
def test_a_catalog_outside_libero_needs_no_lexicon(
    tabletop: InstructionRouter, text: str, expected: str, evidence: str
) -> None:
    r = tabletop.route(text)
    assert r.instruction == expected, r.reason
    assert evidence in r.reason


@pytest.mark.parametrize(
    ("text", "word"),
    [
        ("push the green block to the left", "green"),  # a colour the catalog never uses
        ("lift the red ball from the table", "ball"),  # an object it never uses
        ("push the large red block to the left", "large"),  # a size
        ("rotate the pink block to the left", "left"),  # a direction the catalog has for other blocks only
        ("turn on the fan", "fan"),
        # WordNet files these verbs beside the candidate's ("move", "turn"), as it does the
        # handling verbs "slide" and "twist": a sibling verb outside english.HANDLING_GROUPS is
        # no evidence of the same action
        ("pull the red block to the left", "pull"),
        ("raise the blue block to the right", "raise"),
        ("knock the red block off the table", "knock"),
        ("tilt the drawer", "tilt"),
        ("push the two red blocks to the left", "two"),  # a count where the candidate has one block
    ],
)
def test_an_unknown_attribute_or_object_is_a_contradiction(tabletop: InstructionRouter, text: str, word: str) -> None:
    r = tabletop.route(text)
    assert r.instruction is None and f"'{word}'" in r.reason, r.reason


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("twist the red block to the left", "rotate the red block to the left"),
        ("spin the red block round to the right", "rotate the red block to the right"),  # "round": turning
        ("swivel the blue block round to the left", "rotate the blue block to the left"),
        ("slide the red block to the left", "push the red block to the left"),  # "slide", a catalog verb of the door
        ("push the door left", "slide the door to the left"),  # and "push", one of the blocks
        ("stow the grasped block in the cabinet", "store the grasped block in the cabinet"),
        ("put away the block in your gripper in the cabinet", "store the grasped block in the cabinet"),
        ("take the stacked blocks apart", "unstack the blocks"),  # what "unstack" undoes, said as it is
        ("pull apart the stack of blocks", "unstack the blocks"),
        # the same verbs where the task differs in anything else
        ("twist the pink block to the left", None),  # the catalog rotates the pink block to the right only
        ("slide the orange block to the left", None),
        ("flip the red block to the left", None),  # WordNet's sibling of "rotate" under "turn", another action
        ("flick the light bulb on", "turn on the light bulb"),  # a switch worked: "on"/"off" only
        ("flip the red block up", None),
        ("take the drawer apart", None),  # to dismantle the drawer
        ("un-stack the pile of blocks", "unstack the blocks"),  # "pile", WordNet's synonym of the noun "stack"
        ("undo the stack of blocks", "unstack the blocks"),
        ("could you push the blue one rightwards please", "push the blue block to the right"),
        ("put whatever block you've got grasped into the cabinet", "store the grasped block in the cabinet"),
        ("the drawer is open, please close it", "close the drawer"),
        ("put the blocks into one stack, please", "stack the blocks"),
        # things put on one another are stacked (the catalog stacks)
        ("pile the blocks on top of one another", "stack the blocks"),
        ("pile the blocks up into a stack", "stack the blocks"),
        ("stack the blocks into a tower", "stack the blocks"),
        ("put one block on top of the other", "stack the blocks"),
        ("put the red block on top of the blue block", None),  # which block goes where: no catalog task
        # "place ... in" as its WordNet synonym "lay in", a synonym of "store"; "you've grabbed" is held
        ("place the block in your gripper in the cabinet", "store the grasped block in the cabinet"),
        ("put the block you've grabbed into the drawer", "store the grasped block in the drawer"),
        ("place the red block in the drawer", None),  # a red block, not the one in the gripper
    ],
)
def test_handling_verbs_of_the_same_action(tabletop: InstructionRouter, text: str, expected: str | None) -> None:
    r = tabletop.route(text)
    assert r.instruction == expected, r.reason


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("pick up the barbecue sauce and put it in the basket", "pick up the bbq sauce and place it in the basket"),
        # a spelling variant inside a compound (WordNet: "barbeque" and "barbecue" share a synset)
        ("pick up the barbeque sauce and put it in the basket", "pick up the bbq sauce and place it in the basket"),
        ("pick up the oj and put it in the basket", "pick up the orange juice and place it in the basket"),
        ("pick up the barbecue grill and put it in the basket", None),  # another thing of the barbecue
        ("pick up the bowl of ketchup and put it in the basket", None),  # bowls are catalog things, not packaging
    ],
)
def test_abbreviations_and_spelling_variants_in_compounds(router: InstructionRouter, text: str, expected: str) -> None:
    r = router.route(text)
    assert r.instruction == expected, r.reason


HOUSE = [
    "put the milk in the fridge",
    "take the milk out of the fridge",
    "wipe the dining table",
    "lift the red block from the drawer",
    "lift the red block from the table",
    "store the grasped block in the cabinet",
    "unstack the blocks",
    "stack the blocks",
]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        # a misspelt other name of a catalog thing ("refrigerator" for "fridge")
        ("fetch the milk out of the refridgerator", "take the milk out of the fridge"),
        ("put the carton of milk in the fridge", "put the milk in the fridge"),  # packaging, before "of"
        ("put the carton of juice in the fridge", None),  # another thing in the carton
        ("wipe down the dining room table", "wipe the dining table"),  # WordNet's "dining-room table"
        ("wipe the coffee table", None),
        ("lift the red block that is sitting in the drawer", "lift the red block from the drawer"),
        ("could you raise the red block up from the table surface", "lift the red block from the table"),
        ("store the block you've got gripped in the cupboard", "store the grasped block in the cabinet"),
        ("put the block that's in your hand away in the cabinet", "store the grasped block in the cabinet"),
        ("take the block stack apart, one by one", "unstack the blocks"),
        ("lift the red block that's sitting in the drawer, ta", "lift the red block from the drawer"),
    ],
)
def test_other_names_places_and_holds(text: str, expected: str | None) -> None:
    r = _route(HOUSE, text)
    assert r.instruction == expected, r.reason


SHIPPING = [
    "put the package on the scale",
    "seal the cardboard box with tape",
    "open the cardboard box",
    "empty the trash can",
    "stick the shipping label on the box",
]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        # a modifier one of the noun's WordNet synonyms carries ("weighing machine", "garbage can")
        ("set the package on the weighing scale", "put the package on the scale"),
        ("empty the garbage bin", "empty the trash can"),
        ("put the package on the bathroom scale", None),  # a kind of scale, not another name for it
        # the noun the candidate does its verb with, said as the verb
        ("tape up the cardboard box", "seal the cardboard box with tape"),
        ("tape the shipping label on the box", None),  # "stick" is not done with tape
        ("seal the cardboard box shut with tape", "seal the cardboard box with tape"),  # the result said again
    ],
)
def test_modifiers_instruments_and_results(text: str, expected: str | None) -> None:
    r = _route(SHIPPING, text)
    assert r.instruction == expected, r.reason


def test_a_verbless_move_said_with_to() -> None:
    catalog = ["move the pallet to the loading dock", "move the pallet to the staging area", "wrap the pallet"]
    assert _route(catalog, "pallet to the loading bay, please").instruction == "move the pallet to the loading dock"
    assert _route(catalog, "pallet to the shipping area please").instruction is None
    assert _route(catalog, "move the pallet all the way to the loading dock").instruction == catalog[0]


def test_a_misspelt_british_word_for_a_catalog_thing() -> None:
    catalog = ["push the cart to aisle five", "push the cart to aisle three", "stack the boxes on the pallet"]
    assert _route(catalog, "push the trolly to aisle 5").instruction == "push the cart to aisle five"
    assert _route(catalog, "load the boxes onto the pallet in a stack").instruction == catalog[2]
    assert _route(catalog, "push the trolly to aisle 4").instruction is None


def test_where_the_object_is_said_as_where_it_is_taken_from() -> None:
    catalog = [
        "pick up the bowl from the cabinet and place it on the plate",
        "pick up the cup on the stove and place it on the plate",
    ]
    r = _route(catalog, "pick up the bowl in the cabinet and put it on the plate")
    assert r.instruction == catalog[0] and "where it is taken from" in r.reason, r.reason
    assert _route(catalog, "pick up the bowl in the sink and put it on the plate").instruction is None
    assert _route(catalog, "pick up the bowl from the stove and put it on the plate").instruction is None
    assert _route(catalog, "put the bowl in the cabinet and pick up the plate").instruction is None


def test_another_phrasal_verb_is_no_kind_of_the_candidates() -> None:
    catalog = ["turn on the kettle", "fill the kettle with water", "turn off the stove"]
    # WordNet files "fill up" under "turn" in its sense "change state": not "turn on"
    assert _route(catalog, "fill up the kettle").instruction != "turn on the kettle"
    assert _route(catalog, "switch on the kettle").instruction == "turn on the kettle"
    # British "put the kettle on": nothing after "on" but the request's politeness
    assert _route(catalog, "can you put the kettle on, please").instruction == "turn on the kettle"
    assert _route(catalog, "put the kettle on the stove").instruction is None


def test_a_device_named_by_what_it_makes_either_way() -> None:
    catalog = ["turn on the coffee machine", "turn on the kettle", "turn off the stove"]
    assert _route(catalog, "switch on the coffee maker").instruction == "turn on the coffee machine"
    assert _route(catalog, "turn on the ice maker").instruction is None  # another device
    assert _route(["turn on the coffee maker"], "turn the coffee machine on").instruction == "turn on the coffee maker"


def test_the_encoder_reads_british_nouns_the_american_way() -> None:
    catalog = ["turn off the stove", "turn on the kettle", "empty the bin"]
    r = _route(catalog, "turn off the hob")  # the encoder alone scores it 0.44 against "turn off the stove"
    assert r.instruction == "turn off the stove" and "'turn off the stove'" in r.reason, r.reason
    # where the catalog says the British word itself, its embedding has that word
    assert _route(catalog, "please empty the bins").instruction == "empty the bin"


def test_a_handling_verb_the_catalog_uses_on_the_same_things_keeps_its_own_task() -> None:
    catalog = ["twist the red block", "rotate the blue block", "push the cart to the dock"]
    assert _route(catalog, "twist the blue block").instruction is None  # the catalog twists blocks itself
    assert _route(catalog, "spin the blue block").instruction == "rotate the blue block"
    assert _route(catalog, "slide the cart to the dock").instruction == "push the cart to the dock"


KITCHEN = [
    "put the milk in the fridge",
    "take the milk out of the fridge",
    "hang the towel on the rack",
    "turn on the stove",
    "turn off the stove",
    "put the mug in the dishwasher",
    "stack the boxes on the pallet",
    "stack the blocks",
]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("place the milk carton in the fridge", "put the milk in the fridge"),  # the carton is the milk's packaging
        ("switch the stove off", "turn off the stove"),
        ("separate the stacked blocks", None),  # "stacked" describes the blocks; it does not name the task's verb
        ("hang the towel on the hook", None),  # a hook is not a rack (only a rare sense of "rack" is a hook)
        ("stack the crates on the pallet", None),  # crates are not the boxes, though both are containers
        ("take the milk out of the dishwasher", None),
        # "take" is said only with a source here: "return" (WordNet's synonym of "take" in another
        # sense) to the fridge is no way to take the milk out of it
        # a state said before the request that refers to the thing: the request is the task
        ("the milk is warm, put it in the fridge", "put the milk in the fridge"),
        ("the milk is warm, take it out of the dishwasher", None),
        ("return the milk to the fridge", None),
        ("take the milk to the fridge", None),  # where it goes, not where it comes from
        ("fetch the milk out of the fridge", "take the milk out of the fridge"),
    ],
)
def test_words_that_do_and_do_not_change_the_task(text: str, expected: str | None) -> None:
    r = _route(KITCHEN, text)
    assert r.instruction == expected, r.reason


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("the milk goes in the fridge", "put the milk in the fridge"),  # where it goes says the verb
        ("put the milk back in the fridge", "put the milk in the fridge"),  # "back" before a preposition is no place
        ("I need you to hang the towel on the rack", "hang the towel on the rack"),
        ("hang the towel on the rack neatly", "hang the towel on the rack"),  # a manner adverb says how
        ("could you give the stove a turn off", "turn off the stove"),  # a light verb after politeness
        ("would you be able to stack the blocks", "stack the blocks"),
        ("stack the boxes on the pallet a little bit", "stack the boxes on the pallet"),  # a degree phrase
    ],
)
def test_general_english_that_does_not_change_the_task(text: str, expected: str) -> None:
    r = _route(KITCHEN, text)
    assert r.instruction == expected, r.reason


WAREHOUSE = [
    "scan the barcode on the package",
    "stick the shipping label on the box",
    "load the boxes onto the truck",
    "unload the boxes from the truck",
    "put the package on the scale",
    "put the small box inside the large box",
    "put the bottles in the crate",
    "return the empty tote to the shelf",
]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("scan the barcode on the box", None),  # box and package are the same only as verbs
        ("put the boxes onto the truck", "load the boxes onto the truck"),  # "put" is the catalog's general verb
    ],
)
def test_verbs_count_in_a_verbs_place(text: str, expected: str | None) -> None:
    r = _route(WAREHOUSE, text)
    assert r.instruction == expected, r.reason


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("pick up the orange juice and drop it into the basket", "pick up the orange juice and place it in the basket"),
        (
            "move the black bowl that sits on the cookie box onto the plate",
            "pick up the black bowl on the cookie box and place it on the plate",
        ),
    ],
)
def test_an_unseen_verb_in_the_second_clause_and_a_relative_clause(
    router: InstructionRouter, text: str, expected: str
) -> None:
    r = router.route(text)
    assert r.instruction == expected, r.reason


APPLIANCES = [
    "open the dishwasher",
    "close the dishwasher",
    "open the oven door",
    "close the oven door",
    "put the milk in the fridge",
    "take the milk out of the fridge",
    "put the box on the top shelf",
    "put the box on the bottom shelf",
    "slide the door to the left",
    "wipe the oven door",
]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        # with a verb of opening, a thing's door or lid is the thing, either way round
        ("shut the dishwasher door please", "close the dishwasher"),
        ("open the door of the dishwasher", "open the dishwasher"),
        ("open the oven", "open the oven door"),
        ("close the oven's door", "close the oven door"),
        ("wipe the oven", None),  # not a verb of opening: the door is another object
        ("open the fridge door", None),  # the catalog never opens the fridge
        # a superlative of position is the position
        ("put the box on the highest shelf", "put the box on the top shelf"),
        ("put the box on the lowest shelf", "put the box on the bottom shelf"),
        # an object and where it goes, with no verb at all
        ("milk in the fridge please", "put the milk in the fridge"),
        ("milk out of the fridge", "take the milk out of the fridge"),
        ("the box please", None),  # no place: which shelf?
    ],
)
def test_closures_positions_and_verbless_placements(text: str, expected: str | None) -> None:
    r = _route(APPLIANCES, text)
    assert r.instruction == expected, r.reason


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        # "and" inside "between ... and ..." joins two places, not two goals
        (
            "grab the black bowl between the ramekin and the plate and place it on the plate",
            "pick up the black bowl between the plate and the ramekin and place it on the plate",
        ),
        # a word typed without its vowels is the one catalog word with those consonants
        (
            "pick up the black bowl nxt to the plate and place it on the plate",
            "pick up the black bowl next to the plate and place it on the plate",
        ),
        ("place the bowl onto the stove top", "put the bowl on the stove"),  # a thing's top, as a place
        ("put the wine bottle onto the wine rack", "put the wine bottle on the rack"),  # a modifier said again
        ("put the black bowl between the plate and the bowl", None),  # another place in the pair
        # "shut the door" where the catalog names no door: the microwave's
        (
            "put the white and yellow mug in the microwave and shut the door",
            "put the yellow and white mug in the microwave and close it",
        ),
        ("could u open the middle drawer in the cabinet", "open the middle drawer of the cabinet"),  # texting
        (
            "the black bowl goes in the cabinet's lowest drawer, and then close that drawer",
            "put the black bowl in the bottom drawer of the cabinet and close it",
        ),
        (
            "take the black bowl off the top of the cookie box and put it onto the plate",
            "pick up the black bowl on the cookie box and place it on the plate",
        ),
        # taken off the ramekin, the bowl was on it (not next to it)
        (
            "take the black bowl off the ramekin and place it on the plate",
            "pick up the black bowl on the ramekin and place it on the plate",
        ),
    ],
)
def test_places_said_other_ways(router: InstructionRouter, text: str, expected: str | None) -> None:
    r = router.route(text)
    assert r.instruction == expected, r.reason


WAREHOUSE_UK = [
    "push the cart to aisle three",
    "unload the boxes from the truck",
    "turn on the faucet",
    "tap the screen",
]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("push the trolley to aisle three", "push the cart to aisle three"),  # British for the cart
        ("unload the boxes from the lorries", "unload the boxes from the truck"),  # plural too
        ("turn on the tap", "turn on the faucet"),
        ("tap the screen", "tap the screen"),  # in a verb's place it stays a verb
        ("push the trolley to aisle four", None),  # still another aisle
    ],
)
def test_british_nouns_are_read_the_american_way(text: str, expected: str | None) -> None:
    r = _route(WAREHOUSE_UK, text)
    assert r.instruction == expected, r.reason


CHORES = [
    "sweep the kitchen floor",
    "close the drawer",
    "open the drawer",
    "fill the kettle with water",
    "wash the frying pan",
    "turn on the LED",
    "lift the red block from the drawer",
    "put the cream cheese in the bowl",
    "close the oven door",
    "pick up the black bowl on the wooden cabinet",
]


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("the kitchen floor needs a good sweep", "sweep the kitchen floor"),  # the action said after its object
        ("the drawer needs closing", "close the drawer"),
        ("get the LED switched on", "turn on the LED"),  # a causative: the participle is the action
        ("power on the LED", "turn on the LED"),  # a device verb WordNet lacks
        ("the kitchen floor could use a sweep", "sweep the kitchen floor"),
        ("when you get a sec, sweep the kitchen floor for me", "sweep the kitchen floor"),  # padding
        ("if you could close the drawer right now", "close the drawer"),
        ("when you get a sec, sweep the bathroom floor for me", None),
        ("give the kitchen floor a good sweep", "sweep the kitchen floor"),
        ("hey robot, close the drawer", "close the drawer"),
        ("the cream cheese belongs in the bowl", "put the cream cheese in the bowl"),
        ("give the kitchen floor a sweeping", "sweep the kitchen floor"),
        ("power the LED down", None),  # off, and the catalog only turns it on
        ("the cream cheese should go into the bowl", "put the cream cheese in the bowl"),  # where it should go
        ("fill kettle w/ water", "fill the kettle with water"),  # shorthand
        ("fill the kettle full of water", "fill the kettle with water"),
        ("wash the fry pan", "wash the frying pan"),  # a compound up to inflection
        ("pick up the red block that's in the drawer", "lift the red block from the drawer"),
        ("shut the door on the oven", "close the oven door"),
        ("pick up the black bowl on the wood cabinet", "pick up the black bowl on the wooden cabinet"),
        ("pik up the black bowl on the wooden cabinet", "pick up the black bowl on the wooden cabinet"),
        # and what they must not turn into another task
        ("the kitchen floor needs a good mop", None),
        ("the drawer needs painting", None),
        ("get the LED painted", None),
        ("the cream cheese should go into the fridge", None),
        ("fill the kettle full of milk", None),
        ("pick up the black bowl on the metal cabinet", None),
        # an unseen verb that changes its object is its own task
        ("dry the frying pan", None),
        ("heat the frying pan", None),
        ("pop the frying pan in the sink", None),  # a verb of putting may stand in, but the sink is new
    ],
)
def test_constructions_that_do_and_do_not_change_the_task(text: str, expected: str | None) -> None:
    r = _route(CHORES, text)
    assert r.instruction == expected, r.reason


def test_a_compound_named_by_its_first_word_and_a_participle_that_describes() -> None:
    catalog = [
        "move the pallet to the staging area",
        "move the pallet to the loading dock",
        "scan the barcode on the box",
    ]
    router = InstructionRouter.from_instructions(catalog, cache_dir=False)
    assert router.route("move pallet to staging").instruction == "move the pallet to the staging area"
    assert router.route("move the pallet to loading").instruction == "move the pallet to the loading dock"
    assert router.route("scan the barcode printed on the box").instruction == "scan the barcode on the box"
    assert router.route("move the pallet to parking").instruction is None


def test_a_manner_verb_needs_its_result_said_as_one() -> None:
    router = InstructionRouter.from_instructions(
        ["stack the blocks", "unstack the blocks", "open the drawer", "water the plants", "hang the towel on the rack"],
        cache_dir=False,
    )
    assert router.route("pull the drawer open").instruction == "open the drawer"  # the result, an adjective
    assert router.route("put the towel up on the rack to hang").instruction == "hang the towel on the rack"
    assert router.route("give the plants some water").instruction == "water the plants"  # a light verb
    assert router.route("put the blocks in a stack").instruction == "stack the blocks"  # the place says the action
    assert router.route("put the blocks in a drawer").instruction is None
    bowls = InstructionRouter.from_instructions(["put the apple in a bowl", "stack the bowls"], cache_dir=False)
    assert (
        bowls.route("put the apple in the bowl").instruction == "put the apple in a bowl"
    )  # "bowl" is no catalog verb
    # "stack" here is the thing broken up, not the result: no manner of stacking
    assert router.route("break up the block stack").instruction is None


def test_a_catalog_verb_said_in_another_sense() -> None:
    catalog = ["take the boxes off the pallet", "move the pallet to the loading dock", "stack the boxes on the pallet"]
    router = InstructionRouter.from_instructions(catalog, cache_dir=False)
    # the catalog only takes things off: "take ... to" is carrying, a kind of moving
    assert router.route("take the pallet to the loading dock").instruction == "move the pallet to the loading dock"
    assert router.route("take the pallet to the parking lot").instruction is None
    assert router.route("take the boxes off of the pallet").instruction == "take the boxes off the pallet"


@pytest.mark.parametrize(
    ("catalog", "text", "expected"),
    [
        # a kitchen that throws things in the trash: its bin is the trash can, in the
        # catalog and the query alike
        (["empty the bin", "throw the banana peel in the trash"], "please empty the bins", "empty the bin"),
        (
            ["empty the bin", "throw the banana peel in the trash"],
            "throw the banana peel in the bin",
            "throw the banana peel in the trash",
        ),
        # a warehouse of totes: a bin is not a trash can there, nor a tote either
        (
            ["return the empty tote to the shelf", "throw the wrapper in the trash can"],
            "return the empty bin to the shelf",
            None,
        ),
    ],
)
def test_a_british_noun_with_two_readings_takes_the_catalogs(
    catalog: list[str], text: str, expected: str | None
) -> None:
    r = _route(catalog, text)
    assert r.instruction == expected, r.reason


def test_an_inflected_phrasal_verb_is_the_phrasal_verb(router: InstructionRouter) -> None:
    r = router.route("I need the orange juice picked up and put in the basket")
    assert r.instruction == "pick up the orange juice and place it in the basket", r.reason


def test_off_after_the_verb_is_a_polarity_not_a_source(catalog: list[str], router: InstructionRouter) -> None:
    r = router.route("turn off the stove and put the moka pot on it")
    assert r.instruction is None and "'off'" in r.reason
    ok = router.route("take the bowl off the stove and put it on the plate")
    assert ok.instruction != "turn on the stove and put the moka pot on it"


def test_the_better_evidence_wins_the_word(router: InstructionRouter) -> None:
    """ "take ... and put it": "put" is a synonym of the candidate's "place", "take" only a hypernym."""
    r = router.route("take the butter and put it in the basket")
    assert r.instruction == "pick up the butter and place it in the basket", r.reason
    assert "'put'='place' (WordNet synonym)" in r.reason


def test_swapped_objects_abstain() -> None:
    r = InstructionRouter.from_instructions(
        ["put the small box inside the large box", "open the cardboard box"], cache_dir=False
    )
    assert r.route("put the small box into the large box").instruction == "put the small box inside the large box"
    swapped = r.route("put the large box inside the small box")
    assert swapped.instruction is None and "each other's places" in swapped.reason


def test_wordnet_relations() -> None:
    wn = get_wordnet()
    assert wn.relation("cube", "block") == "synonym"
    assert wn.relation("put", "place") == "synonym"
    assert wn.relation("open", "close") == "antonym"
    assert wn.relation("pull", "push") == "antonym"
    assert wn.relation_pos("spin", "rotate") == ("hyponym", "v")
    assert wn.relation_pos("chocolate milk", "milk") == ("hyponym", "n")
    assert wn.relation("green", "red") is None  # siblings: both colours, not the same thing
    assert wn.relation("one", "two") is None
    assert ("pot", "n") in wn.lemmas("pots") and ("close", "v") in wn.lemmas("closed")
    assert wn.is_kind_of("bottle", "container") and not wn.is_kind_of("ketchup", "container")
    assert wn.relation("zzzz", "block") is None and not wn.knows("zzzz")


def test_contrasts_come_from_the_catalog() -> None:
    from collections import Counter

    bags = [
        Counter(s.split())
        for s in ("push red block left", "push red block right", "push blue block left", "open drawer")
    ]
    c = _contrasts(bags)
    assert c["left"] == {"right"} and c["red"] == {"blue"} and "open" not in c


def test_exact_routing_loads_no_wordnet(catalog: list[str]) -> None:
    lazy = InstructionRouter.from_instructions(catalog, lazy=True, cache_dir=False)
    assert lazy.route("put the bowl on the plate").method == "exact"
    assert lazy._analyzer.wordnet is not None  # it can load ...
    fresh = InstructionRouter.from_instructions(catalog, lazy=True, cache_dir=False)
    fresh.route("put the bowl on the plate")
    assert not fresh._bags  # ... but an exact match never analysed the catalog's words


def test_swapped_goals_abstain(router: InstructionRouter) -> None:
    """Same words as a catalog task, other goal: only the clause check can see it."""
    r = router.route("put the white mug on the right plate and put the yellow and white mug on the left plate")
    assert r.instruction is None
    ok = router.route("put the yellow and white mug on the right plate and the white mug on the left plate")
    assert ok.instruction == "put the white mug on the left plate and put the yellow and white mug on the right plate"


def test_missing_goal_abstains(router: InstructionRouter) -> None:
    r = router.route("put the black bowl on top of the wooden cabinet")
    assert r.instruction is None and "goal" in r.reason
    # "put" maps to the goal clause's "place", but a verb alone does not say which goal
    assert "'plate'" in r.reason


def test_unrelated_instruction_is_below_threshold(router: InstructionRouter) -> None:
    r = router.route("fold the towel")
    assert r.instruction is None and "below the threshold" in r.reason


def test_without_the_check_the_same_near_miss_goes_to_a_wrong_expert(catalog: list[str]) -> None:
    """The ablation the routing evaluation measures, on one case."""
    plain = InstructionRouter.from_instructions(
        catalog, threshold=0.75, margin=0.03, discriminative=False, cache_dir=False
    )
    r = plain.route("put the black bowl in the top drawer of the cabinet and close it")
    assert r.instruction == "put the black bowl in the bottom drawer of the cabinet and close it"  # wrong task


def test_threshold_and_margin_are_configurable(catalog: list[str]) -> None:
    strict = InstructionRouter.from_instructions(catalog, threshold=0.999, cache_dir=False)
    r = strict.route("place the bowl on the plate")
    assert r.instruction is None and "below the threshold 1.00" in r.reason
    wide = InstructionRouter.from_instructions(
        catalog, threshold=0.5, margin=0.9, discriminative=False, cache_dir=False
    )
    r = wide.route("place the bowl on the plate")
    assert r.instruction is None and "margin" in r.reason
    with pytest.raises(ConfigError):
        InstructionRouter.from_instructions(catalog, threshold=3.0, cache_dir=False)


def test_edge_cases(catalog: list[str]) -> None:
    empty = InstructionRouter.from_instructions([], cache_dir=False)
    assert empty.route("put the bowl on the plate").reason.startswith("the catalog is empty")
    r = InstructionRouter.from_instructions(catalog, cache_dir=False)
    assert r.route("  ?! ").instruction is None
    first = r.route("place the bowl on the plate")
    assert "place the bowl on the plate" in r._query_cache  # a repeat skips the forward pass
    assert r.route("place the bowl on the plate").instruction == first.instruction == "put the bowl on the plate"
    exact_only = InstructionRouter.from_instructions(catalog, embedding=False)
    assert exact_only.route("PUT THE BOWL ON THE PLATE").method == "exact"
    assert "embedding fallback is off" in exact_only.route("place the bowl on the plate").reason
    dup = InstructionRouter.from_instructions(
        ["Put the bowl on the plate", "put the bowl on the plate."], embedding=False
    )
    assert len(dup) == 1 and dup.route("put the bowl on the plate").instruction == "Put the bowl on the plate"


def test_lazy_router_loads_nothing_for_exact_matches(catalog: list[str]) -> None:
    lazy = InstructionRouter.from_instructions(catalog, lazy=True, cache_dir=False)
    assert lazy.route("put the bowl on the plate").method == "exact"
    assert lazy.matrix is None
    assert lazy.route("place the bowl on the plate").instruction == "put the bowl on the plate"
    assert lazy.matrix is not None


def test_catalog_embeddings_persist_on_disk(tmp_path: Path, catalog: list[str]) -> None:
    EmbeddingStore._memory.clear()
    first = InstructionRouter.from_instructions(catalog, cache_dir=tmp_path)
    assert first.embedded_count == len(catalog)
    assert list(tmp_path.glob("*.npz"))
    EmbeddingStore._memory.clear()  # a new process: only the disk knows them
    second = InstructionRouter.from_instructions([*catalog, "put the ketchup in the microwave"], cache_dir=tmp_path)
    assert second.embedded_count == 1
    assert second.matrix is not None and first.matrix is not None
    np.testing.assert_allclose(second.matrix[: len(catalog)], first.matrix, atol=1e-6)
    # a damaged cache file is ignored, never fatal
    for f in tmp_path.glob("*.npz"):
        f.write_bytes(b"not a zip")
    EmbeddingStore._memory.clear()
    third = InstructionRouter.from_instructions(catalog, cache_dir=tmp_path)
    assert third.embedded_count == len(catalog)


def test_direct_encoder_matches_sentence_transformers() -> None:
    enc = get_encoder(None)
    texts = ["put the bowl on the plate", "pick up the black bowl next to the cookie box and place it on the plate"]
    ours = enc.encode(texts)
    ref = enc.model.encode(texts, normalize_embeddings=True, convert_to_numpy=True)
    np.testing.assert_allclose(ours, ref, atol=1e-5)
    assert ours.dtype == np.float32 and np.allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-5)


def test_model_path_is_configurable(monkeypatch: pytest.MonkeyPatch) -> None:
    packaged = resolve_model_path(None)
    assert Path(packaged, "model.safetensors").is_file()
    monkeypatch.setenv("CORAL_EMBEDDING_MODEL", packaged)
    assert resolve_model_path(None) == packaged
    with pytest.raises(ConfigError, match="cannot load the embedding model"):
        get_encoder("/nonexistent/model/folder")


def test_difflib_baseline(catalog: list[str]) -> None:
    base = DifflibRouter.from_instructions(catalog)
    assert base.route("Put the bowl on the plate!").method == "exact"
    r = base.route("put the bowl on the plat")
    assert (r.method, r.instruction) == ("difflib", "put the bowl on the plate")
    assert base.route("fold the towel").method == "none"
    # difflib's failure: a near-identical instruction goes to the wrong expert
    assert base.route("pick up the black bowl next to the plate and place it on the stove").instruction is not None


def test_routing_evaluation_targets(lexicon_router: InstructionRouter, data: dict) -> None:
    """The data set's shape, and the LIBERO lexicon's targets on the splits it was tuned on: no wrong expert, >= 90%."""
    from benchmarks.routing_eval import evaluate

    per_task: dict[str, int] = {}
    for p in data["paraphrases"]:
        per_task[p["expected"]] = per_task.get(p["expected"], 0) + 1
    assert len(data["catalog"]) == 40 and set(per_task) == {t["instruction"] for t in data["catalog"]}
    assert min(per_task.values()) >= 4
    assert len(data["out_of_catalog"]) >= 40
    # The splits the lexicon router was tuned and first measured on; the later rows have their own figures.
    tuned = {"dev", "test", "holdout", "holdout2"}
    rows = {
        **data,
        "paraphrases": [p for p in data["paraphrases"] if p["split"] in tuned],
        "out_of_catalog": [o for o in data["out_of_catalog"] if o["split"] in tuned],
    }
    res = evaluate(lexicon_router.route, rows, None)
    assert res["wrong_expert_rate"] == 0.0, res["misses"]
    assert res["paraphrases"]["accuracy"] >= 0.9


@pytest.mark.parametrize("domain", ["libero", "tabletop", "kitchen", "warehouse"])
def test_default_router_on_every_domain_dev_split(domain: str) -> None:
    """No wrong expert on any domain's dev rows, with no word list for any of them."""
    from benchmarks.routing_eval import DOMAINS, evaluate, load_data, select

    path, _, dev, _ = DOMAINS[domain]
    rows = select(load_data(path), dev)
    assert len(rows["paraphrases"]) >= 50 and len(rows["out_of_catalog"]) >= 16
    r = InstructionRouter.from_instructions([t["instruction"] for t in rows["catalog"]], cache_dir=False)
    res = evaluate(r.route, rows, None)
    assert res["wrong_experts"] == 0, res["misses"]
    assert res["paraphrases"]["accuracy"] >= 0.6
