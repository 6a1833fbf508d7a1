// Modal dialogs of the page.

// A small confirmation dialog (no window.confirm: it blocks the page's polling).
const confirmDialog = document.getElementById("confirm-dialog");
export function confirmAction(text, yesLabel) {
  document.getElementById("confirm-text").textContent = text;
  document.getElementById("confirm-yes").textContent = yesLabel;
  confirmDialog.showModal();
  return new Promise((resolve) => {
    const done = (v) => {
      confirmDialog.close();
      form.removeEventListener("submit", yes);
      no.removeEventListener("click", nope);
      confirmDialog.removeEventListener("cancel", nope);
      resolve(v);
    };
    const form = document.getElementById("confirm-form");
    const no = document.getElementById("confirm-no");
    const yes = (e) => {
      e.preventDefault();
      done(true);
    };
    const nope = (e) => {
      e.preventDefault();
      done(false);
    };
    form.addEventListener("submit", yes);
    no.addEventListener("click", nope);
    confirmDialog.addEventListener("cancel", nope);
  });
}
