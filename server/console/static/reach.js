// The e-stop one Tab away from any control (issue 24's target; docs/console.md): Tab from a control lands
// on the e-stop, and the next Tab goes on to the control after the one focus came from, so the normal
// order is kept, with the e-stop between every two stops. Shift+Tab from the e-stop goes back to where
// focus came from; elsewhere Shift+Tab is the browser's own. Hand-written because no browser or ARIA
// pattern offers "this one control is always next"; it is a few lines over the DOM's own focus order.

const FOCUSABLE = "button, input, textarea, select, a[href], [tabindex]:not([tabindex='-1'])";

function focusables() {
  return [...document.querySelectorAll(FOCUSABLE)].filter((el) => !el.disabled && el.offsetParent !== null
    && el.tabIndex >= 0);
}

/** The first focusable control after `el` in document order (wrapping to the first), never the e-stop. */
function after(el, estop) {
  const all = focusables().filter((x) => x !== estop);
  return all.find((x) => el.compareDocumentPosition(x) & Node.DOCUMENT_POSITION_FOLLOWING) || all[0] || null;
}

export function keepEstopInReach(estop) {
  let from = null;
  document.addEventListener("keydown", (e) => {
    if (e.key !== "Tab" || e.altKey || e.ctrlKey || e.metaKey) return;
    const here = document.activeElement;
    if (here === estop) {
      if (!from || !from.isConnected) return;
      const next = e.shiftKey ? (from.disabled || from.offsetParent === null ? null : from) : after(from, estop);
      if (next) { e.preventDefault(); next.focus(); }
      return;
    }
    if (!e.shiftKey && here && here !== document.body && here.matches(FOCUSABLE)) {
      e.preventDefault();
      from = here;
      estop.focus();
    }
  }, true);
}
